_target_: lightning.Trainer
accelerator: auto
devices: 1
max_epochs: 10
log_every_n_steps: 10
gradient_clip_val: 10.0
# 32-true (default) or bf16-mixed: CPU/GPU autocast to bfloat16; README "Profiles and what
# changed" has its measured speed-up and its effect on a 1-epoch run.
precision: 32-true
num_sanity_val_steps: 0
enable_progress_bar: true
# torch.use_deterministic_algorithms: on CPU the backward of advanced indexing (index_put_ with
# accumulate) is otherwise multithreaded with atomic adds, and two runs of one seed at scale=cpu
# drift apart after a few steps. `warn` (not true) so that CUDA ops with no deterministic kernel
# (grid_sample's backward) warn instead of stopping the run. Measured no slower on CPU.
deterministic: warn
