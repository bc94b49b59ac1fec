# Ablation "FCN": per-actor FCN on rotated RoI features, no CoordConv, no messages; scene = P_agg.
defaults:
  - _base
  - _self_

coordconv: false
actor_actor: false
actor_scene: false
scene_actor: false
