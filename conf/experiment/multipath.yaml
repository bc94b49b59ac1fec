# @package _global_
# Paper row multipath: model=multipath, default loss and curriculum.
defaults:
  - override /model: multipath
