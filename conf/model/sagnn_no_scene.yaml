# Ablation "SA-GNN w/o scene node": actor-to-actor messages only; scene = P_agg.
defaults:
  - _base
  - _self_

coordconv: true
actor_actor: true
actor_scene: false
scene_actor: false
