"""ecsv_recon.export."""
