"""ecsv_recon.pipeline."""
