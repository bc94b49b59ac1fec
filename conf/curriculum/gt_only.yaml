# The prediction head always trains on ground-truth boxes.
_target_: pedpnp.training.curriculum.Curriculum
warmup_steps: 0
step_every: 1
drop: 0.0
start: 1.0
floor: 1.0
gt_boxes: detectable
