# @package _global_
# Paper row stgat: model=stgat, default loss and curriculum.
defaults:
  - override /model: stgat
