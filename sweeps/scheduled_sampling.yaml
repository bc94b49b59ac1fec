# @package _global_
# The paper's scheduled-sampling table: with (paper schedule) and without (detections from the start).
hydra:
  sweeper:
    params:
      +experiment: sagnn,sagnn_no_ss
