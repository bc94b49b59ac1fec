# Detections from the first step (the paper's "w/o SS" row).
_target_: pedpnp.training.curriculum.Curriculum
warmup_steps: 0
step_every: 1
drop: 0.0
start: 0.0
floor: 0.0
