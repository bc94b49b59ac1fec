# pedpnp: the composed config of `python -m pedpnp.train`. Groups: paths data model backbone loss
# curriculum optim scheduler trainer callbacks logger scale (and `+experiment=<row>`, a
# paper-table row, and `+sweep=<name>`). `scale` comes last so it sets sizes for every group; command-line overrides win
# over all of them. The keys, types and allowed ranges of the top-level scalars and of the blocks
# optim, detection, grid, actor_grid and metrics are pedpnp.runs.schema's dataclasses; their
# values are set here (and by `scale`), once.
defaults:
  - _self_
  - paths: default
  - data: simtown
  - model: sagnn
  - backbone: pixor
  - loss: default
  - curriculum: paper
  - optim: adam
  - scheduler: none
  - trainer: default
  - callbacks: default
  - logger: mlflow
  - scale: cpu
  # after scale: an actor grid that holds the dataset's horizon where the scale's does not
  - optional data_grid: ${data}_${scale}

seed: 0
experiment_name: pedpnp
# Failure and recovery (README): `resume=true` continues the newest run of this config from its
# checkpoints/last.ckpt, written every `ckpt_every_n_steps` optimiser steps (0: after validation
# only); a NaN/Inf loss term stops the run (`stop`) or drops that update with a warning (`skip`).
# `resume=auto` (DVC's train stage): continue this folder's run if it is this config's and code's
# and unfinished; else start anew, moving another run's files to <folder>.replaced-<time>.
resume: false
ckpt_every_n_steps: 50
nan_policy: stop
# Test the best checkpoint after fit (metrics.json beside model.ckpt, the run's test metrics).
# false: fit only; `python -m pedpnp.evaluate ckpt=<out>/model.ckpt` tests it (DVC's train stage:
# its evaluate stage does, so each checkpoint is tested once).
test: true
# What `train` returns (for sweepers) and what ModelCheckpoint keeps the best of.
optimized_metric: val/scene_avg_map
optimized_mode: max
# Centre distance (m) for matching detections to ground truth: motion targets and motion metrics.
match_radius: 0.5

detection:
  pos_radius: 0.75      # anchor positive within this distance (m) of a detectable centroid
  min_points: 1         # pedestrians with fewer LiDAR points are neither targets nor counted by AP
  score_threshold: 0.1  # decoded detections below this are dropped before NMS
  # recall: after NMS keep the detections at or above the score at which the detector reached
  # metrics.recall_point on the last validation pass (the paper's common-recall operating point);
  # fixed: keep every detection >= score_threshold (see pedpnp.training.module)
  operating_point: recall
  nms_radius: 0.3       # distance NMS (paper)
  pre_nms_top_k: 256
  max_detections: 64
  box_size: [0.6, 0.6]
  header_width: 64

metrics:
  ap_thresholds: [0.3, 0.5]   # detection AP centre distances (m); nuScenes: [0.5, 1.0, 2.0, 4.0]
  recall_point: 0.7           # the common detection recall of the operating point
  calibration_bins: 10        # equal-width bins of the reliability diagram (ACE, MCE)
  ap_bins: 10000              # scene-AP bins, uniform in logit on [-16, 16]; AP within 1e-3 of exact
  min_rmse_top_m: 25          # M of min_rmse@M
  figures_every_n_epochs: 0   # figures to MLflow every N val epochs; 0: last epoch only; -1: never
  num_panels: 2               # qualitative BEV frames per figure set
  dt: ${data.spec.dt}         # seconds per future step: the data's frame spec (metrics.json, figures)
  coverage_threshold: 0.5     # missed-pedestrian coverage: a true cell counts at >= this probability
  max_recall_min_prob: 0.01   # scene/agg_max_recall: an occupied cell counts at >= this probability
  # the occupancy target's disc radius (m): the missed-pedestrian AP rasterises the missed truths
  occupancy_radius: ${data.occupancy_radius}

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d_%H-%M-%S.%f}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S.%f}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  callbacks:
    mlflow_sweep:  # one parent MLflow run per multirun; creates the store before jobs start
      _target_: pedpnp.runs.sweep.MlflowSweepCallback
