# @package _global_
# Paper row sagnn: model=sagnn, default loss and curriculum.
defaults:
  - override /model: sagnn
