# The GPU default: the paper's vehicle model trained on the Waymo-like synthetic dataset
# (64 beams, 75 m, about 150k points a frame). Sized for about ten minutes on one H100
# (12 epochs of 1,600 frames at about 38 frames/s in bf16, then evaluation; docs/results.md);
# pass --max-minutes to bound a run and --resume to continue it.
model:
  classes:
    - {name: vehicle, center_z: 0.75}
data:
  synthetic: {preset: waymo, train_frames: 1600, val_frames: 160}
  num_workers: 12
train:
  batch_size: 4
  epochs: 12
  warmup_epochs: 0.5
  checkpoint_every: 500
