# The paper's tables and figures from nothing: `dvc repro` (params in params.yaml).
# simulate -> train (variant x seed) -> evaluate (variant x seed) -> tables, figures.
stages:
  simulate:
    cmd: python -m pedpnp.simulate scale=${scale} data.cache_dir=data/${scale}
    deps:
      - src/pedpnp/data
      - src/pedpnp/simulate.py
      - conf/data/simtown.yaml
      - conf/scale/${scale}.yaml
    params:
      - scale
    outs:
      - data/${scale}

  train:
    matrix:
      variant: ${variants}
      seed: ${seeds}
    cmd: >-
      python -m pedpnp.train +variant=${item.variant} seed=${item.seed} scale=${scale}
      trainer.max_epochs=${epochs} curriculum.warmup_steps=${ss_warmup_steps}
      curriculum.step_every=${ss_step_every} data.cache_dir=data/${scale} experiment_name=pipeline-${scale}
      hydra.run.dir=runs/${item.variant}/seed${item.seed}
    deps:
      - data/${scale}
      - src/pedpnp
      - conf
    params:
      - scale
      - epochs
      - ss_warmup_steps
      - ss_step_every
    outs:
      - runs/${item.variant}/seed${item.seed}

  evaluate:
    matrix:
      variant: ${variants}
      seed: ${seeds}
    cmd: >-
      python -m pedpnp.evaluate +variant=${item.variant} ckpt=runs/${item.variant}/seed${item.seed}/model.ckpt
      scale=${scale} data.cache_dir=data/${scale} out_dir=eval/${item.variant}/seed${item.seed}
      log_mlflow=false hydra.run.dir=eval/${item.variant}/seed${item.seed}
    deps:
      - data/${scale}
      - runs/${item.variant}/seed${item.seed}/model.ckpt
      - src/pedpnp
      - conf
    params:
      - scale
    outs:
      - eval/${item.variant}/seed${item.seed}

  tables:
    cmd: python -m pedpnp.report.tables --eval eval --out tables --metrics metrics/tables.json --paper ${paper_tables}
    deps:
      - eval
      - src/pedpnp/report
      - ${paper_tables}
    outs:
      - tables:
          cache: false
    metrics:
      - metrics/tables.json:
          cache: false

  figures:
    cmd: python -m pedpnp.report.figures --eval eval --out figures
    deps:
      - eval
      - src/pedpnp/report
      - src/pedpnp/visualize.py
    outs:
      - figures:
          cache: false

plots:  # one line per variant: scene precision-recall at the final future step
  - figures/pr_main:
      x: recall
      y: precision
      template: linear
  - figures/pr_ablation:
      x: recall
      y: precision
      template: linear
