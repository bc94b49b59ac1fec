# @package _global_
# Paper row (multi-task table): SA-GNN with the loss weights (λ1..λ4) 1, 1, 0.5, 1.
defaults:
  - override /model: sagnn

loss:
  weights:
    class_: 1
    reg: 1
    pred: 0.5
    scene: 1
