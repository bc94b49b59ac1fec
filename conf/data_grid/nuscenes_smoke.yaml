# @package _global_
# nuScenes (4 s) at this scale: the scale's actor grid is too small for the horizon.
defaults:
  - horizon_5s
