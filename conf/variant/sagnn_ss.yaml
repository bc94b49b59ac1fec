# @package _global_
# Pipeline variant: SA-GNN with scheduled sampling (curriculum=paper; its lengths follow the scale).
defaults:
  - override /model: sagnn
  - override /curriculum: paper
