# The CPU default (python tools/train.py with no arguments and no GPU): the tiny synthetic
# sensor (32 beams, 32 m, about 25k points a frame) and a narrow PillarOD with the paper's
# structure (BEV + cylindrical views, bilinear gather, three backbone blocks, both heads),
# sized to train and evaluate within 15 minutes on 2 CPU cores: one core trains (a single
# intra-op thread, which a shared machine cannot stall), one DataLoader worker generates
# the frames on the other.
model:
  classes:
    - {name: vehicle, center_z: 0.75}
  grid: {x_range: [-34, 34], y_range: [-34, 34], z_range: [-2, 4], shape: [136, 136]}
  cylindrical: {azimuth_bins: 512, z_bins: 16, z_range: [-2, 4]}
  pointnet_channels: 32
  view_net: {embed_channels: 16, channels: 16, upsample_channels: 16}
  pointwise_channels: 32
  fusion_channels: 32
  backbone: {layers: [2, 3, 3], channels: [32, 32, 64], upsample_channels: [32, 32, 32]}
  head: {width: 32, layers: 2}
data:
  synthetic: {val_frames: 100}
  num_workers: 1
train:
  steps: 800
  warmup_steps: 50
  ema_decay: 0.99
  cpu_threads: 1
  log_every: 10
  checkpoint_every: 200
