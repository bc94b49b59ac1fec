# @package _global_
# Hyper-parameter search with Optuna (TPE) on what `train` returns: the best `optimized_metric`
# (default val/scene_avg_map), maximised or minimised as `optimized_mode` says.
#   python -m pedpnp.train -m +sweep=search [hydra.sweeper.n_trials=40] [any override]
# Parallel trials: add hydra/launcher=local (joblib) hydra.sweeper.n_jobs=2.
# Needs the `sweep` extra (pip install -e '.[sweep]'). The study lives in memory (storage: null):
# optuna 2.10, the newest hydra-optuna-sweeper 1.3 allows, cannot use RDB storage with
# SQLAlchemy 2, so a stopped search does not resume. Best parameters and value are written to
# <sweep dir>/optimization_results.yaml; every trial is a child of the sweep's MLflow parent run.
defaults:
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe

hydra:
  sweeper:
    direction: ${optimized_mode}imize  # max -> maximize, min -> minimize
    study_name: pedpnp-search
    storage: null
    n_trials: 20
    n_jobs: 1
    sampler:
      seed: ${seed}
      n_startup_trials: 5
    params:
      optim.lr: tag(log, interval(1.0e-4, 3.0e-3))
      loss.weights.reg: interval(0.5, 2.0)
      loss.weights.pred: interval(0.5, 2.0)
      loss.weights.scene: interval(0.25, 2.0)
