# @package _global_
# Pipeline variant sagnn: model=sagnn, default loss and curriculum.
defaults:
  - override /model: sagnn
