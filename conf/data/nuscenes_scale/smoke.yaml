# data=nuscenes at scale=smoke: the smoke scale's short horizon (seconds, for tests).
sim:
  horizon: ${grid.horizon}
