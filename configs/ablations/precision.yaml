# The V100 path (issue 14): fp16 autocast with loss scaling, the only mixed precision a V100
# has, against bf16 on the same preset and seeds. "amp auto" is bf16 on cards that have it
# (A100, H100), so on those that row is Table 6's "Bilinear" and is not trained twice.
caption: "Mixed precision: fp16 with loss scaling (the V100 path) vs bf16"
class: vehicle
preset: ablation_vehicle
tiny_preset: ablation_tiny
rows:
  - name: bf16 (amp auto)
    set: []
  - name: fp16 + loss scaling
    set: [train.amp=fp16]
