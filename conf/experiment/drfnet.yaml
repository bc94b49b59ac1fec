# @package _global_
# Paper row drfnet: model=drfnet, default loss and curriculum.
defaults:
  - override /model: drfnet
