# @package _global_
# Pipeline variant spagnn: model=spagnn, default loss and curriculum.
defaults:
  - override /model: spagnn
