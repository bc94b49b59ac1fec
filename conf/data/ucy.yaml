# Real pedestrian tracks (ETH/UCY format) replayed through the SimTown sensor model; empty map.
# Splits by file (leave-Zara03-out style). `root: null` = the tracks packaged with pedpnp
# (src/pedpnp/resources/eth_ucy, README there); data.root= or PEDPNP_UCY_ROOT: any folder of such files.
# Timing follows the literature, not the scale: dt = 0.4 s (the annotation step), 12 future steps
# (4.8 s), 8 history steps; the scale still sets the grid, sweeps and sensor sizes.
_target_: pedpnp.data.ucy.datamodule.UCYDataModule
root: ${oc.env:PEDPNP_UCY_ROOT,null}
cache_dir: ${oc.env:PEDPNP_CACHE,.cache}
history_steps: 8
scene_stride: 4
occupancy_radius: 0.3
batch_size: 4
num_workers: 0
generate_workers: 1
files:
  train: [crowds_zara01.txt, crowds_zara02.txt, students001.txt]
  val: [students003.txt]
  test: [crowds_zara03.txt]
# [first, count]: count scenes per split (-1 = all); first is ignored for recorded data.
splits:
  train: [0, -1]
  val: [0, -1]
  test: [0, -1]
voxel:
  z_min: ${grid.z_min}
  z_max: ${grid.z_max}
  z_res: ${grid.z_res}
spec:              # the frame spec (pedpnp.data.spec.FrameSpec): the scale's grid, this timing
  x_min: ${grid.x_min}
  x_max: ${grid.x_max}
  y_min: ${grid.y_min}
  y_max: ${grid.y_max}
  resolution: ${grid.resolution}
  num_sweeps: ${grid.num_sweeps}
  horizon: 4.8
  dt: 0.4
sim:               # the sensor model's knobs (pedpnp.data.simtown.SimKnobs)
  sweep_dt: 0.4        # one sweep per annotation (exact positions); 0.1 interpolates between them
  frames_per_scene: 8
  frame_stride: 4.0    # seconds between t0s of a scene
  num_parked_cars: 6   # static occluders per scene
  ego_speed: [0.0, 0.5]
  ego_stop_prob: 0.5
  beams: 32
  azimuth_steps: 720
