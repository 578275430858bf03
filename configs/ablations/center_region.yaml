# Not a paper table: the pillar head's positives (loss.center_region). The paper and its
# release make every cell inside a box positive; the rows below make only the cells of each
# box's central part positive and the outer ring background (FCOS-style centre sampling).
# Asks whether edge cells, which regress a distant centre, are what keeps the pillar head
# behind the anchor head (docs/ablations.md, Table 3).
caption: "Pillar head positives: every cell inside a box vs the box's centre region"
class: vehicle
preset: ablation_vehicle
tiny_preset: ablation_tiny
rows:
  - name: Every cell inside (paper)
    set: [loss.center_region=1.0]
  - name: Centre three quarters (x 0.75)
    set: [loss.center_region=0.75]
  - name: Centre half (length and width x 0.5)
    set: [loss.center_region=0.5]
  - name: Centre quarter (x 0.25)
    set: [loss.center_region=0.25]
