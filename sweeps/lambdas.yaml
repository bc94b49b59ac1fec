# @package _global_
# The five λ rows of the paper's multi-task table (conf/loss/*.yaml; `default` is 1, 1, 1, 0.5).
hydra:
  sweeper:
    params:
      loss: w1-1-1-1,w1-1-0.5-1,default,w1-1-2-1,w1-1-1-2
