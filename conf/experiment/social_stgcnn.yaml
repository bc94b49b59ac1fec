# @package _global_
# Paper row social_stgcnn: model=social_stgcnn, default loss and curriculum.
defaults:
  - override /model: social_stgcnn
