# Where the CPU default's 3D AP goes (issue: 3D AP 0.16x BEV): the README main job's preset
# with one change per row. Measured on the GPU in fp32 with no time budget
# (--set train.amp=off --set train.max_minutes=null), 2 seeds a row; docs/results.md.
caption: "3D box quality on synthetic_tiny: regression weights, position scale, height map, z reference"
class: vehicle
preset: synthetic_tiny
tiny_preset: synthetic_tiny
rows:
  - name: tiny default
    set: []
  - name: z h weight 3
    set: ["loss.code_weights=[1, 1, 3, 1, 1, 3, 1, 1, 1, 1]"]
  - name: z h weight 3 metres
    set: ["loss.code_weights=[1, 1, 3, 1, 1, 3, 1, 1, 1, 1]", model.head.position_scale=metres]
  - name: z h weight 3 reg weight 2
    set: ["loss.code_weights=[1, 1, 3, 1, 1, 3, 1, 1, 1, 1]", loss.reg_weight=2]
  - name: height map
    set: [model.head.height_features=true]
  - name: height map z h weight 3
    set: [model.head.height_features=true, "loss.code_weights=[1, 1, 3, 1, 1, 3, 1, 1, 1, 1]"]
  - name: z from points
    set: [model.head.z_reference=points_top]
