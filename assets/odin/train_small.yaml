# ODIN: the documented small training configuration (2 CPU cores, about an hour of training).
# python -m engine.odin.train --config assets/odin/train_small.yaml --out out/odin_small --export assets/odin/odin.pt
data:
  rooms: 30              # synthetic rooms, 8 RGB-D fragments each (3DMatch-like)
  room_scans: 8
  objects: 8             # synthetic objects, 8 turntable-like depth views each
  object_scans: 8
  sites: 6               # synthetic outdoor sites, 6 terrestrial laser scans each
  site_scans: 6
  points_per_scan: 20000
  noise: 1.0             # nominal sensor noise models
  outlier_fraction: 0.01
  kinect_pairs_per_capture: 20   # self-supervised crop pairs per real Kinect capture (no GT needed)
  min_overlap: 0.1
  max_overlap: 0.8
  validation_rooms: 2    # held-out synthetic rooms (validation curve)
  seed: 1000
model: {}                # the defaults of engine.odin.config.ModelConfig
loss: {}                 # the defaults of engine.odin.config.LossConfig
train:
  seed: 0
  steps: 2400
  lr: 0.001
  min_lr: 0.00002
  warmup: 100
  prior_probability: 0.5
  sinkhorn_iterations: 30
  checkpoint_every: 200
  validate_every: 600
  validation_pairs: 12
  max_minutes: 58
  threads: 1
  workers: 1
