"""ecsv_recon.traj."""
