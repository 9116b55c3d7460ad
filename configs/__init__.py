"""Pipeline presets (YAML), installed as the package ``ecsv_recon_configs``."""
