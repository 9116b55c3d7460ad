"""ecsv_recon.metrics."""
