# @package _global_
# UCY leave-one-file-out (docs/results.md, "Real motion"): every packaged UCY file held out once,
# for FCN, SA-GNN and MultiPath (the strongest baseline of the main table):
#   python -m pedpnp.train -m data=ucy +sweep=ucy_holdout [any override]
hydra:
  sweeper:
    params:
      +holdout: crowds_zara01,crowds_zara02,crowds_zara03,students001,students003,uni_examples
      +experiment: fcn,sagnn,multipath
