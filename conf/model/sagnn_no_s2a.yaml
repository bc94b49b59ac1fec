# Ablation "SA-GNN w/o scene-to-actor": scene node fed by actors, predicts the scene; actors do not read it.
defaults:
  - _base
  - _self_

coordconv: true
actor_actor: true
actor_scene: true
scene_actor: false
