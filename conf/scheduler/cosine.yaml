# Cosine decay per optimiser step from optim.lr to min_lr_ratio * optim.lr at the run's last step.
name: cosine
min_lr_ratio: 0.0
