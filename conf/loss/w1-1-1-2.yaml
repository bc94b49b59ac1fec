# λ = (1, 1, 1, 2): a row of the paper's multi-task table.
defaults:
  - default
  - _self_

weights:
  class_: 1
  reg: 1
  pred: 1
  scene: 2
