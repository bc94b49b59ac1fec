# Local multi-process DDP without a re-launched command: processes are spawned from this one
# (e.g. CPU, gloo): python -m pedpnp.train trainer=ddp_spawn trainer.devices=2 trainer.accelerator=cpu
# SpawnDDPStrategy brings rank 0's results (best score, test metrics) back to the main process, which
# writes model.ckpt and metrics.json once. See trainer/ddp.yaml for sync_batchnorm.
defaults:
  - default
  - _self_

accelerator: auto
devices: 2
num_nodes: 1
strategy:
  _target_: pedpnp.training.distributed.SpawnDDPStrategy
  find_unused_parameters: true  # see trainer/ddp.yaml
sync_batchnorm: true
