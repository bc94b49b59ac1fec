# SA-GNN (paper Algorithm 1): actor-actor, actor-scene and scene-actor messages.
defaults:
  - _base
  - _self_

coordconv: true
actor_actor: true
actor_scene: true
scene_actor: true
