# `python -m pedpnp.evaluate ckpt=<checkpoint path or MLflow run id>`: the training config plus
# what evaluation needs. The network (architecture, seed, operating point) comes from the checkpoint
# (PnPModule.load_from_checkpoint); a checkpoint written before that existed is upgraded from the
# config.yaml beside it. Data, detection post-processing and metric keys are this command's.
defaults:
  - config
  - _self_

ckpt: ???
# With a run id: which of the run's checkpoints ("best": the monitored one, "last").
ckpt_select: best
# Where metrics.json and the PNGs go (default: the Hydra output dir).
out_dir: null
# Log metrics and figures to MLflow (the given run, or a new "evaluate" run for a path).
log_mlflow: true
num_panels: 4
# bootstrap.npz: every metrics.json scalar (per-step keys left out) on `replicates` resamples of the
# test scenes, drawn with `seed`; one seed for every run pairs the resamples across runs. 0: none.
bootstrap:
  replicates: 200
  seed: 0

hydra:
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d_%H-%M-%S.%f}
