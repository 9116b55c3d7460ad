# Slow hand-held rigs: small baseline, short range, small motion between frames.
ingest:
  max_pixels: 43008     # aspect kept; null keeps the source size
poses:
  backend: orbslam3
depth:
  backend: auto     # compact with TTT, compact-sgbm without (--no-ttt)
  num_disparities: 96
ttt:
  enabled: true
  flow_scale: 3.0       # finer left-right target: better depth and edges on 4 of 4 rooms (docs/depth_ttt.md)
consistency:
  neighbours: 6         # slow motion: neighbours overlap a lot, ask for more agreement
  min_views: 3
  rel_tol: 0.02
fusion:
  voxel_size: null
  depth_max: null
  max_rel_error: 0.05
  trunc_voxels: 5.0
export:
  mesh_formats: [ply]
