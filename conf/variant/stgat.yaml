# @package _global_
# Pipeline variant stgat: model=stgat, default loss and curriculum.
defaults:
  - override /model: stgat
