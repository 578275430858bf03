# Where the CPU default's 3D AP goes (issue: 3D AP 0.16x BEV): the README main job's preset
# with one change per row. Measured on the GPU in fp32 with no time budget
# (--set train.amp=off --set train.max_minutes=null), 2 seeds a row; docs/results.md.
caption: "3D box quality on synthetic_tiny: position scale, regression weights, height map, IoU score, box fusion"
class: vehicle
preset: synthetic_tiny
tiny_preset: synthetic_tiny
rows:
  - name: tiny default (diagonal)
    set: []
  - name: metres
    set: [model.head.position_scale=metres]
  - name: metres zh3
    set: [model.head.position_scale=metres, "loss.code_weights=[1, 1, 3, 1, 1, 3, 1, 1, 1, 1]"]
  - name: metres height map zh3
    set: [model.head.position_scale=metres, model.head.height_features=true, "loss.code_weights=[1, 1, 3, 1, 1, 3, 1, 1, 1, 1]"]
  - name: metres height map zh3 iou
    set: [model.head.position_scale=metres, model.head.height_features=true, "loss.code_weights=[1, 1, 3, 1, 1, 3, 1, 1, 1, 1]", model.head.iou_score=true]
  - name: metres height map zh3 iou fusion
    set: [model.head.position_scale=metres, model.head.height_features=true, "loss.code_weights=[1, 1, 3, 1, 1, 3, 1, 1, 1, 1]", model.head.iou_score=true, decode.box_fusion_iou=0.5, decode.nms_iou_type=bev, "model.classes=[{name: vehicle, center_z: 0.75, nms_iou: 0.5}]"]
  - name: size height map zh3 iou
    set: [model.head.position_scale=size, model.head.height_features=true, "loss.code_weights=[1, 1, 3, 1, 1, 3, 1, 1, 1, 1]", model.head.iou_score=true]
