# Driving footage (KITTI-like): fast forward motion, wide baseline, far depth.
ingest:
  max_pixels: 43008   # the area of the paper's 384x112, with the clip's own aspect (configs/paper.yaml: 384x112 as written)
poses:
  backend: orbslam3   # --poses gt uses the sequence's ground truth
  source_resolution: true
depth:
  backend: auto     # compact with TTT, compact-sgbm without (--no-ttt)
  num_disparities: 64
  block_size: 5
ttt:
  enabled: true
consistency:
  neighbours: 4
  min_views: 2
  rel_tol: 0.03
fusion:
  voxel_size: null      # null: derived (depth_max / 256, >= 1 cm)
  depth_max: null       # null: f*B*max_rel_error/0.25px, capped by the 98th depth percentile
  max_rel_error: 0.05
  trunc_voxels: 4.0
  min_component_share: 0.002
export:
  mesh_formats: [ply]
