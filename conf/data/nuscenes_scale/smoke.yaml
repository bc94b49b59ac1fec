# data=nuscenes at scale=smoke: the smoke scale's short horizon (seconds, for tests).
spec:
  horizon: ${grid.horizon}
