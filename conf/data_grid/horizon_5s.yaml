# @package _global_
# An actor grid for horizons up to ~5 s of walking: 16 x 16 m at 0.5 m, shifted 4 m forward along
# the heading (x in [-4, 12), y in [-8, 8)). On the six UCY files at 4.8 s it holds every training
# (actor, step) target but 1 in 10^4 (docs/data.md); the scales' smoke/cpu grids (8 / 12 m,
# centred) lose 20 % / 1.2 % of them. Selected per (data, scale) by conf/config.yaml's data_grid.
actor_grid:
  height: 32
  width: 32
  resolution: 0.5
  offset_x: 4.0
