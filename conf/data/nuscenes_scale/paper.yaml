# data=nuscenes at scale=paper: the paper's nuScenes voxelisation (appendix): 0.1 x 0.1 x 0.2 m over
# 80 x 80 m centred on the car -> 800 x 800 input, C and the scene grid 200 x 200 at 0.4 m.
spec:
  x_min: -40.0
  x_max: 40.0
  y_min: -40.0
  y_max: 40.0
  resolution: 0.1
