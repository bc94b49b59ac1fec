# @package _global_
# Paper row spagnn: model=spagnn, default loss and curriculum.
defaults:
  - override /model: spagnn
