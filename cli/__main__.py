"""``python -m ecsv_recon_cli``."""

from .main import main

main()
