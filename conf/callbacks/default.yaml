# The Lightning callbacks of `python -m pedpnp.train`, in this order (an entry set to null is
# left out: callbacks.step_seeds=null). Resume needs all three: StepSeeds makes each step's
# random draws a function of (seed, step), ResumeCheckpoint writes checkpoints/last.ckpt every
# ckpt_every_n_steps steps and on SIGTERM, ModelCheckpoint keeps the best optimized_metric and
# (save_last) last.ckpt after every validation, overwriting the same file.
step_seeds:
  _target_: pedpnp.training.callbacks.StepSeeds
  seed: ${seed}
resume_checkpoint:
  _target_: pedpnp.training.callbacks.ResumeCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  every_n_steps: ${ckpt_every_n_steps}
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  monitor: ${optimized_metric}
  mode: ${optimized_mode}
  save_last: true
  enable_version_counter: false  # last.ckpt is shared with ResumeCheckpoint: overwrite it
figure_logger:  # validation figures and BEV panels into MLflow (metrics.figures_every_n_epochs, num_panels)
  _target_: pedpnp.training.callbacks.FigureLogger
actor_grid_check:  # logs (and warns above max_share) the share of training targets off the actor grid
  _target_: pedpnp.training.callbacks.ActorGridCheck
  max_share: 0.01
