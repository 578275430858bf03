# Not a paper table: why, on the GPU, every pair of views trails BEV alone (Table 5,
# docs/ablations.md). Two leads, one row each, against the two rows they modify:
# - the second view's pillar statistics. A cylindrical or spherical pillar is a ray: it
#   collects points from the sensor out to 75 m, so its covariance (up to ~950 m^2 on an
#   ablation_vehicle frame) and mean offsets (up to ~57 m) are two to four orders of
#   magnitude beyond the BEV pillar's, and heavy-tailed. "BEV decoration" keeps both view
#   CNNs but decorates the points with the BEV pillars' statistics only.
# - bf16. The PointNet's input carries raw x, y up to 75 m, which bf16 rounds to 0.5 m,
#   beside offsets of centimetres; fp16 already scored 4 points above bf16 (precision
#   table). "fp32" trains without autocast.
# BEV and BEV + CYV are Table 5's rows (adopted, not trained again).
caption: "Two views against one on the GPU: the second view's decoration, and bf16"
class: vehicle
preset: ablation_vehicle
tiny_preset: ablation_tiny
rows:
  - name: BEV
    set: ["model.views=[bev]"]
  - name: BEV + CYV
    set: ["model.views=[bev, cyv]"]
  - name: BEV + CYV, BEV decoration
    set: ["model.views=[bev, cyv]", "model.decoration.views=[bev]"]
  - name: BEV + SPV, BEV decoration
    set: ["model.views=[bev, spv]", "model.decoration.views=[bev]"]
  - name: BEV + CYV, fp32
    set: ["model.views=[bev, cyv]", train.amp=off]
