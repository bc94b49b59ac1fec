# @package _global_
# Pipeline variant multipath: model=multipath, default loss and curriculum.
defaults:
  - override /model: multipath
