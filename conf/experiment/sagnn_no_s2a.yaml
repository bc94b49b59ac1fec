# @package _global_
# Paper row sagnn_no_s2a: model=sagnn_no_s2a, default loss and curriculum.
defaults:
  - override /model: sagnn_no_s2a
