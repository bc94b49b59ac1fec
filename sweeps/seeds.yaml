# @package _global_
# Seed variance: python -m pedpnp.train -m +sweep=seeds model=sagnn
hydra:
  sweeper:
    params:
      seed: 0,1,2
