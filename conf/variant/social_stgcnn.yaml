# @package _global_
# Pipeline variant social_stgcnn: model=social_stgcnn, default loss and curriculum.
defaults:
  - override /model: social_stgcnn
