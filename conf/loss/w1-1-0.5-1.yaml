# λ = (1, 1, 0.5, 1): a row of the paper's multi-task table.
defaults:
  - default
  - _self_

weights:
  class_: 1
  reg: 1
  pred: 0.5
  scene: 1
