# @package _global_
# The paper's main comparison: the five baselines and SA-GNN over one backbone and detector.
# python -m pedpnp.train -m +sweep=baselines [any override]
hydra:
  sweeper:
    params:
      +experiment: spagnn,multipath,drfnet,stgat,social_stgcnn,sagnn
