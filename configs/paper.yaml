# The paper's ECSV as written (its KITTI experiment, Table 3 "ECSV"): L^LR + L^T + L^C, the
# literal squared contrastive loss, Adam at 4e-5 for 20 epochs, consecutive pairs, lambda 0.1,
# 384x112. Substitutions the project cannot avoid: DIS/SGBM flow for FlowNet2, the compact net
# for LEAStereo, ORB-SLAM3 for ORB-SLAM2 (docs/depth_ttt.md lists them with their reasons).
ingest:
  width: 384
  height: 112
poses:
  backend: orbslam3
depth:
  backend: compact
ttt:
  enabled: true
  losses: [lr, t, c]
  contrastive: squared
  edge_source: d0
  lr: 4.0e-5
  lr_warmup: 0
  epochs: 20
  pairs: consecutive
  pairs_per_step: 1
  lam: 0.1
  upsample: bilinear
