"""ecsv_recon.depth."""
