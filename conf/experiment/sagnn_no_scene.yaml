# @package _global_
# Paper row sagnn_no_scene: model=sagnn_no_scene, default loss and curriculum.
defaults:
  - override /model: sagnn_no_scene
