# The paper's optimiser: Adam at a fixed rate (with `scheduler=none`, the default).
name: adam
lr: 1.0e-3
weight_decay: 0.0
betas: [0.9, 0.999]
