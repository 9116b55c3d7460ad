"""ecsv_recon.ttt."""
