# The paper's pedestrian model (Table 7): backbone strides (1, 2, 2) with upsampling
# (1, 2, 4), so the heads run at the full 512 x 512 BEV resolution; NMS 3D IoU 0.2. Data as in
# waymo_vehicle.yaml (synthetic Waymo-like frames, or --set data.dataset=waymo ...).
model:
  classes:
    - {name: pedestrian, center_z: 0.9}
  backbone:
    strides: [1, 2, 2]
    upsample_strides: [1, 2, 4]
data:
  synthetic: {preset: waymo}
