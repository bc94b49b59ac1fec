# nuScenes (v1.0-mini or v1.0-trainval) through the Frame contract: src/pedpnp/data/nuscenes/.
# `root` is required: data.root=/path/to/nuscenes (the folder holding v1.0-*/, samples/, sweeps/,
# maps/) or PEDPNP_NUSCENES_ROOT. Keyframes at 2 Hz: dt = 0.5 s; horizon 4 s (the paper's nuScenes
# setting). The input grid is data.spec's x/y range and resolution, centred on the ego car: the
# scale's grid at smoke and cpu; at scale=paper the paper's nuScenes voxels (80 x 80 m at 0.1 m,
# 0.2 m height bins; scene grid 200 x 200 at 0.4 m) from nuscenes_scale/paper.yaml. With data=nuscenes
# the top-level `grid.*` keys are the scale's defaults; data.spec.* is what is used (as for UCY).
# The scale's data.sim.* (SimTown's simulator knobs) is accepted and unused here.
defaults:
  - _self_
  - optional nuscenes_scale@_here_: ${scale}
_target_: pedpnp.data.nuscenes.datamodule.NuScenesDataModule
root: ${oc.env:PEDPNP_NUSCENES_ROOT,null}
version: v1.0-mini
cache_dir: ${oc.env:PEDPNP_CACHE,.cache}
# pedpnp split -> devkit split (python-sdk/nuscenes/utils/splits.py) or a list of scene names.
# For a *-mini version train/val mean mini_train (8 scenes) / mini_val (2). The official test
# scenes carry no annotations, so test evaluates on val.
scene_splits:
  train: train
  val: val
  test: val
# [first, count]: keep the first count scenes of each split (-1 = all); first is ignored.
splits:
  train: [0, -1]
  val: [0, -1]
  test: [0, -1]
keyframe_stride: 1     # keyframes between frames (1: every 0.5 s)
sweep_stride: 1        # LIDAR_TOP sweeps (20 Hz) between stacked sweeps
min_point_range: 1.0   # metres around the sensor (x-y) dropped: the car's own roof
# category.name glob patterns that are pedestrians; a Lyft Level-5 database: [pedestrian].
# A pattern matching no category of category.json is named in one warning.
pedestrian_categories: ["human.pedestrian.*"]
scene_stride: 4
occupancy_radius: 0.3
batch_size: 4
num_workers: 0
generate_workers: 1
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
  horizon: 4.0
  dt: 0.5
