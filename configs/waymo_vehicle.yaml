# The paper's vehicle model at its sizes (Wang et al. 2020, Table 7). Every model default of
# pillar_od/config.py is this model (512 x 512 BEV grid over +-75.2 m, 2560 x 100 cylindrical
# grid, backbone strides (2, 1, 2) with upsampling (1, 1, 2), output 256 x 256), so only the
# class prior and the data are named here. Data: the Waymo-like synthetic sensor (about 180k
# points a frame); for real Waymo frames converted by tools/convert_waymo.py pass
#   --set data.dataset=waymo --set data.waymo.root=/data/waymo
model:
  classes:
    - {name: vehicle, center_z: 0.9}
data:
  synthetic: {preset: waymo}
