# @package _global_
# Paper row fcn: model=fcn, default loss and curriculum.
defaults:
  - override /model: fcn
