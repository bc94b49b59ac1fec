# Parallel sweep jobs on this machine, one process each (joblib, loky backend):
#   python -m pedpnp.train -m hydra/launcher=local hydra.launcher.n_jobs=2 +sweep=seeds
# Each job is a single-process run (trainer=default or ddp_spawn; not trainer=ddp, which
# re-launches the command). The MLflow store and experiment are created before the jobs start.
# Needs the `sweep` extra.
defaults:
  - joblib
  - _self_

n_jobs: 2
backend: loky
prefer: processes
