# @package _global_
# The paper's sizes (ATG4D setting; docs/design.md "Paper hyperparameters"), for GPUs. Future step dt is
# not given by the paper: 0.5 s here (14 steps over 7 s).
grid:
  x_min: -10.0       # 10 m behind, 70 m ahead, 80 m wide
  x_max: 70.0
  y_min: -40.0
  y_max: 40.0
  resolution: 0.2    # 400 x 400 input; C and the scene grid are 100 x 100 at 0.8 m
  z_min: 0.0
  z_max: 3.2         # 16 height bins of 0.2 m above the ground
  z_res: 0.2
  num_sweeps: 10
  horizon: 7.0
  dt: 0.5
actor_grid:
  height: 64
  width: 64
  resolution: 0.5
  offset_x: 0.0
backbone:            # paper: LiDAR 2,2,3,6 x 32..256; map 2,2,3,3 x 16..128; header 4 x 256
  lidar_widths: [32, 64, 128, 256]
  lidar_layers: [2, 2, 3, 6]
  map_widths: [16, 32, 64, 128]
  map_layers: [2, 2, 3, 3]
  header_width: 256
  header_layers: 4
model:
  state_channels: 128
  emb_channels: 96      # F_actor input D = 2 x 96 = 192
  message_channels: 256 # D'
  scene_channels: 128
  rounds: 2
  actor_layers: 2
detection:
  header_width: 128
  pos_radius: 0.6
optim:
  lr: 1.25e-5
data:
  batch_size: 1
  sim:
    beams: 64
    azimuth_steps: 2048
    num_pedestrians: 60
    frames_per_scene: 20
trainer:
  max_epochs: 50
