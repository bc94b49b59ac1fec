# @package _global_
# Pipeline variant: SA-GNN with the loss weights (λ1..λ4) 1, 1, 0.5, 1 (the paper's multi-task table).
defaults:
  - override /model: sagnn
  - override /loss: w1-1-0.5-1
