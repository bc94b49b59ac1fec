# @package _global_
# The default: trains in minutes on a 2-core CPU.
grid:
  x_min: -20.0
  x_max: 20.0
  y_min: -20.0
  y_max: 20.0
  resolution: 0.25   # input voxel size (m); the scene grid is 4x coarser (1 m)
  z_min: 0.0
  z_max: 2.5
  z_res: 0.25
  num_sweeps: 5
  horizon: 3.0
  dt: 0.5
actor_grid:        # 12 m: a 3 s horizon at 1.8 m/s stays inside it
  height: 24
  width: 24
  resolution: 0.5
  offset_x: 0.0
backbone:
  lidar_widths: [16, 32, 64, 96]
  lidar_layers: [1, 2, 2, 2]
  map_widths: [8, 16, 32, 32]
  map_layers: [1, 1, 2, 2]
  header_width: 64
  header_layers: 3
model:             # per-actor work dominates at ~24 pedestrians per frame: keep the head narrow
  state_channels: 16
  emb_channels: 8
  message_channels: 32
  scene_channels: 16
trainer:
  max_epochs: 10
curriculum:        # scheduled sampling fitted to the run: detections only from 70 % of its steps
  fit_fraction: 0.7
