# One SLURM job per sweep job, each one multi-GPU DDP run: SLURM starts `trainer.devices` tasks on
# each of `trainer.num_nodes` nodes, one GPU each, and Lightning's SLURM environment makes them the
# DDP ranks (no re-launch). Set trainer.devices / num_nodes on the command line, not as sweep axes:
# the launcher reads them once per multirun.
#   python -m pedpnp.train -m hydra/launcher=slurm_ddp trainer=ddp trainer.devices=4 \
#     hydra.launcher.partition=<partition> hydra.launcher.timeout_min=600 +sweep=seeds
# Needs the `sweep` extra and a SLURM cluster; MLFLOW/PEDPNP paths must be on a shared filesystem.
defaults:
  - submitit_slurm
  - _self_

nodes: ${trainer.num_nodes}
tasks_per_node: ${trainer.devices}
gpus_per_node: ${trainer.devices}
cpus_per_task: 4
timeout_min: 240
