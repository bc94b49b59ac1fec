# @package _global_
# Paper row fcn_coordconv: model=fcn_coordconv, default loss and curriculum.
defaults:
  - override /model: fcn_coordconv
