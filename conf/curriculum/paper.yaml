# Scheduled sampling of the paper: 100 % ground truth for 10k iterations, then 10 % less every 5k,
# then detections only. scale=cpu and scale=smoke set fit_fraction, which fits the lengths to the
# run (the paper's 2:1 warm-up:step proportion, detections only from that fraction of the steps).
_target_: pedpnp.training.curriculum.Curriculum
warmup_steps: 10000
step_every: 5000
drop: 0.1
start: 1.0
floor: 0.0
fit_fraction: null
gt_boxes: detectable  # ground-truth frames feed pedestrians with >= detection.min_points points
