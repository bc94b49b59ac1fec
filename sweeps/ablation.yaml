# @package _global_
# The paper's ablation ladder (its table's rows, conf/experiment/*):
#   python -m pedpnp.train -m +sweep=ablation [any override]
hydra:
  sweeper:
    params:
      +experiment: fcn,fcn_coordconv,sagnn_no_scene,sagnn_no_s2a,sagnn
