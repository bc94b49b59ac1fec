# Scheduled sampling of the paper: 100 % ground truth for 10k iterations, then 10 % less every 5k
# (scale=paper; scale=cpu and scale=smoke shrink the lengths to their run lengths).
_target_: pedpnp.lit.curriculum.Curriculum
warmup_steps: 10000
step_every: 5000
drop: 0.1
start: 1.0
floor: 0.0
