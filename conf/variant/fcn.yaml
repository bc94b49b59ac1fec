# @package _global_
# Pipeline variant fcn: model=fcn, default loss and curriculum.
defaults:
  - override /model: fcn
