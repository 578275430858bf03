# The preset of the paper's comparisons on the GPU (tools/ablate.py): the Waymo-like
# synthetic sensor (64 beams, 75 m, so the 50 m+ range bin the paper's effects live in is
# populated) and the paper's vehicle model at half its widths, so that a table's rows
# (2 seeds each) train side by side on one H100 within a few 10-minute jobs.
model:
  classes:
    - {name: vehicle, center_z: 0.75}
  pointnet_channels: 64
  view_net: {embed_channels: 64, channels: 64, upsample_channels: 64}
  pointwise_channels: 64
  fusion_channels: 64
  backbone: {channels: [64, 64, 128], upsample_channels: [64, 64, 64]}
  head: {width: 64}
data:
  synthetic: {preset: waymo, train_frames: 800, val_frames: 100}
  num_workers: 3
train:
  batch_size: 4
  epochs: 8
  warmup_epochs: 0.5
  # 1,600 steps: the default 0.999 would leave 20% of the random initial weights in the
  # evaluated average (every AP below 2% on the first GPU table); 0.99 averages the last
  # ~100 steps, as ablation_tiny does.
  ema_decay: 0.99
  checkpoint_every: 200
  val_pictures: 0
