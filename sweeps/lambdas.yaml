# @package _global_
# The five λ rows of the paper's multi-task table (conf/experiment/sagnn_w*.yaml; `sagnn` is the
# default 1, 1, 1, 0.5).
hydra:
  sweeper:
    params:
      +experiment: sagnn_w1-1-1-1,sagnn_w1-1-0.5-1,sagnn,sagnn_w1-1-2-1,sagnn_w1-1-1-2
