# @package _global_
# Pipeline variant fcn_coordconv: model=fcn_coordconv, default loss and curriculum.
defaults:
  - override /model: fcn_coordconv
