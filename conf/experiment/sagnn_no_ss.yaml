# @package _global_
# Paper row: SA-GNN trained on detections from the first step (the paper's "w/o SS" row).
defaults:
  - override /model: sagnn
  - override /curriculum: none
