# Ablation "FCN + CoordConv": actor-frame coordinates added to the RoI features.
defaults:
  - _base
  - _self_

coordconv: true
actor_actor: false
actor_scene: false
scene_actor: false
