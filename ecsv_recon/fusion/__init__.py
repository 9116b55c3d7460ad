"""ecsv_recon.fusion."""
