# SimTown, the built-in synthetic benchmark (generated on first use into cache_dir).
_target_: pedpnp.data.simtown.datamodule.SimTownDataModule
cache_dir: ${oc.env:PEDPNP_CACHE,.cache}
scene_stride: 4
occupancy_radius: 0.3
batch_size: 4
num_workers: 0
generate_workers: 2
# split: [first scene seed, number of scenes]; disjoint seed ranges keep the splits apart.
# Val and test are drawn by one generator with one set of knobs, so they differ only by seed; at
# 4 frames per scene, 80 training scenes are 320 frames (80 optimiser steps per epoch at batch 4),
# and 40 val and 40 test scenes (160 frames each) are the units of the bootstrap CIs over scenes.
splits:
  train: [0, 80]
  val: [100000, 40]
  test: [200000, 40]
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
  frames_per_scene: 4   # frames 1 s apart are alike: more towns buy more than more frames
  frame_stride: 1.0
  num_pedestrians: 40
  num_parked_cars: 10
  beams: 32
  azimuth_steps: 720
