# @package _global_
# Seconds: a tiny world and network for tests and CI.
grid:
  x_min: -12.8
  x_max: 12.8
  y_min: -12.8
  y_max: 12.8
  resolution: 0.4
  z_min: 0.0
  z_max: 2.4
  z_res: 0.4
  num_sweeps: 2
  horizon: 2.0
  dt: 0.5
actor_grid:
  height: 16
  width: 16
  resolution: 0.5
  offset_x: 0.0
backbone:
  lidar_widths: [8, 8, 16, 16]
  lidar_layers: [1, 1, 1, 1]
  map_widths: [4, 4, 8, 8]
  map_layers: [1, 1, 1, 1]
  header_width: 16
  header_layers: 2
model:
  state_channels: 8
  emb_channels: 4
  message_channels: 16
  scene_channels: 8
  rounds: 1
  actor_layers: 1
detection:
  pos_radius: 1.0
  header_width: 16
data:
  batch_size: 2
  generate_workers: 1
  splits:
    train: [0, 2]
    val: [100000, 1]
    test: [200000, 1]
  sim:
    frames_per_scene: 2
    num_pedestrians: 12
    num_parked_cars: 4
    beams: 16
    azimuth_steps: 360
trainer:
  max_epochs: 2
  log_every_n_steps: 1
curriculum:        # scheduled sampling fitted to the run: detections only from 70 % of its steps
  fit_fraction: 0.7
