# The CPU default (python tools/train.py with no arguments and no GPU): the tiny synthetic
# sensor (32 beams, 32 m, about 25k points a frame) and a narrow PillarOD with the paper's
# structure (BEV + cylindrical views, bilinear gather, three backbone blocks, both heads),
# sized to generate its data, train and evaluate within 15 minutes on 2 CPU cores: one core
# trains (a single intra-op thread, which a busy machine cannot stall the way two threads
# waiting on each other can), one DataLoader worker generates the frames on the other (the
# tiny sensor generates about 40 frames a second, so no cache is needed).
#
# Tuned for the budget (docs/results.md): batch 1 (twice the updates of batch 2 for the
# same frames), rotation augmentation of +-0.2 rad instead of +-pi/4 (the streets are
# axis-aligned; learning every heading does not fit in the budget), EMA 0.99 (0.999 averages
# over most of a short run), the axis_sincos heading (vehicle BEV AP 0.535 against 0.477 for
# sincos and 0.163 for the paper's direct form after 3,000 steps; tools/compare_headings.py).
# train.max_minutes fits the 4,000-step schedule into 13 minutes on a slower machine.
#
# Tuned for 3D boxes (docs/results.md, "3D box quality"): x, y offsets in metres (the paper's
# equations; the prior's diagonal put SmoothL1's quadratic zone at +-0.54 m and cost 29 BEV
# points), the LiDAR height map beside the head's input and z, height weighted x3 in the
# regression (the backbone alone carried too little absolute height: z was near the prior's),
# and weighted box fusion after NMS (each kept box the score-weighted mean of its cluster).
model:
  preset: narrow  # configs/models/narrow.yaml: the widths and depths of the narrow network
  classes:
    - {name: vehicle, center_z: 0.75}
  grid: {x_range: [-34, 34], y_range: [-34, 34], z_range: [-2, 4], shape: [136, 136]}
  cylindrical: {z_range: [-2, 4]}
  head: {heading: axis_sincos, position_scale: metres, height_features: true}
data:
  synthetic: {val_frames: 100}
  augment: {rotation_max: 0.2}
  num_workers: 1
loss:
  code_weights: [1, 1, 3, 1, 1, 3]  # dx dy dz dl dw dh (the heading's values weigh 1)
decode: {box_fusion_iou: 0.5}
train:
  batch_size: 1
  steps: 4000
  warmup_steps: 200
  ema_decay: 0.99
  cpu_threads: 1
  checkpoint_every: 500
  max_minutes: 13
