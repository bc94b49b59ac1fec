# @package _global_
# Paper row (multi-task table): SA-GNN with the loss weights (λ1..λ4) 1, 1, 1, 1.
defaults:
  - override /model: sagnn

loss:
  weights:
    class_: 1
    reg: 1
    pred: 1
    scene: 1
