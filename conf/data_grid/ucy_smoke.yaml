# @package _global_
# UCY (4.8 s) at this scale: the scale's actor grid is too small for the horizon.
defaults:
  - horizon_5s
