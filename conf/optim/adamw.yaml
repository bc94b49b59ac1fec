# Adam with decoupled weight decay (Loshchilov & Hutter).
name: adamw
lr: 1.0e-3
weight_decay: 0.01
betas: [0.9, 0.999]
