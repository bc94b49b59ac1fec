# Multi-GPU DistributedDataParallel: python -m pedpnp.train trainer=ddp trainer.devices=4
# One process per device (Lightning re-launches the command for ranks 1..N-1 on one machine; under
# SLURM, hydra/launcher=slurm_ddp starts one task per device). Metrics are torchmetrics states
# reduced across ranks at compute; only global rank 0 logs to MLflow and writes files.
# The network normalises with GroupNorm (per sample), so sync_batchnorm changes nothing today; it is
# on so that any BatchNorm layer added later is synchronised.
defaults:
  - default
  - _self_

accelerator: gpu
devices: 2
num_nodes: 1
# Unused parameters are found per step: some get no gradient on some steps (e.g. the actor
# branch without boxes), and DDP without this waits for them forever (a hang at scale=smoke).
strategy: ddp_find_unused_parameters_true
sync_batchnorm: true
