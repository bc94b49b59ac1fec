# L = λ1 L_class + λ2 L_reg + λ3 L_pred + λ4 L_scene (paper: 1, 1, 1, 0.5).
weights:
  _target_: pedpnp.training.losses.LossWeights
  class_: 1.0
  reg: 1.0
  pred: 1.0
  scene: 0.5
hard_negative_ratio: 3.0
# sum: each term summed over its samples per frame, as the paper (its λ were cross-validated on
# sums); mean: each term divided by its sample count (every term O(1)). See pedpnp.training.losses.
reduction: mean
# Whether the scene BCE trains the actor forecasts through P_agg (every model alike: SA-GNN, its
# ablations and the five baselines); false: P_agg enters the scene output detached, so the actor
# head learns from the motion loss only. Measured both ways: docs/protocol.md.
scene_grad_to_actors: false
