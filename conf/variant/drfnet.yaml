# @package _global_
# Pipeline variant drfnet: model=drfnet, default loss and curriculum.
defaults:
  - override /model: drfnet
