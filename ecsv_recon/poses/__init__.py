"""ecsv_recon.poses."""
