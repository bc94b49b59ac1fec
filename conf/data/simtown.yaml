# SimTown, the built-in synthetic benchmark (generated on first use into cache_dir).
_target_: pedpnp.data.simtown.datamodule.SimTownDataModule
cache_dir: ${oc.env:PEDPNP_CACHE,.cache}
scene_stride: 4
occupancy_radius: 0.3
batch_size: 4
num_workers: 0
generate_workers: 2
# split: [first scene seed, number of scenes]; disjoint seed ranges keep the splits apart.
splits:
  train: [0, 40]
  val: [100000, 8]
  test: [200000, 8]
voxel:
  z_min: ${grid.z_min}
  z_max: ${grid.z_max}
  z_res: ${grid.z_res}
spec:              # the frame spec (pedpnp.data.spec.FrameSpec): the scale's grid.*
  x_min: ${grid.x_min}
  x_max: ${grid.x_max}
  y_min: ${grid.y_min}
  y_max: ${grid.y_max}
  resolution: ${grid.resolution}
  num_sweeps: ${grid.num_sweeps}
  horizon: ${grid.horizon}
  dt: ${grid.dt}
sim:               # the simulator's own knobs (pedpnp.data.simtown.SimKnobs)
  frames_per_scene: 8
  frame_stride: 1.0
  num_pedestrians: 40
  num_parked_cars: 10
  beams: 32
  azimuth_steps: 720
