# @package _global_
# The paper's ablation ladder: python -m pedpnp.train -m +sweep=ablation [any override]
hydra:
  sweeper:
    params:
      model: fcn,fcn_coordconv,sagnn_no_scene,sagnn_no_s2a,sagnn
