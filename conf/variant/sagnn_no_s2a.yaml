# @package _global_
# Pipeline variant sagnn_no_s2a: model=sagnn_no_s2a, default loss and curriculum.
defaults:
  - override /model: sagnn_no_s2a
