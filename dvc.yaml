# The paper's tables and figures from nothing: `dvc repro` (params in params.yaml).
# simulate -> train (variant x seed) -> evaluate (variant x seed) -> tables, figures. `train_more` /
# `evaluate_more` are the same stages over `more_variants` x `more_seeds`.
stages:
  simulate:  # data=nuscenes reads your copy: set PEDPNP_NUSCENES_ROOT (README, nuScenes)
    cmd: python -m pedpnp.simulate data=${data} scale=${scale} data.cache_dir=data/${data}-${scale}
    deps:
      - src/pedpnp/data
      - src/pedpnp/cli/simulate.py
      - src/pedpnp/core
      - conf/data
      - conf/scale/${scale}.yaml
    params:
      - data
      - scale
    outs:
      - data/${data}-${scale}

  train: &train
    matrix:
      variant: ${variants}
      seed: ${seeds}
    cmd: >-
      python -m pedpnp.train +variant=${item.variant} seed=${item.seed} data=${data} scale=${scale}
      trainer.max_epochs=${epochs} curriculum.fit_fraction=${ss_fit_fraction}
      data.cache_dir=data/${data}-${scale}
      experiment_name=pipeline-${data}-${scale} hydra.run.dir=runs/${item.variant}/seed${item.seed}
    deps:
      - data/${data}-${scale}
      - src/pedpnp
      - conf
    params:
      - data
      - scale
      - epochs
      - ss_fit_fraction
    outs:
      - runs/${item.variant}/seed${item.seed}

  train_more:  # the same stage for the rows that get fewer seeds (params.yaml)
    <<: *train
    matrix:
      variant: ${more_variants}
      seed: ${more_seeds}

  evaluate: &evaluate
    matrix:
      variant: ${variants}
      seed: ${seeds}
    cmd: >-
      python -m pedpnp.evaluate +variant=${item.variant} ckpt=runs/${item.variant}/seed${item.seed}/model.ckpt
      data=${data} scale=${scale} data.cache_dir=data/${data}-${scale}
      'metrics.ap_thresholds=[0.3,0.5,1.0,2.0,4.0]' out_dir=eval/${item.variant}/seed${item.seed}
      log_mlflow=false hydra.run.dir=eval/${item.variant}/seed${item.seed}
    deps:
      - data/${data}-${scale}
      - runs/${item.variant}/seed${item.seed}/model.ckpt
      - src/pedpnp
      - conf
    params:
      - data
      - scale
    outs:
      - eval/${item.variant}/seed${item.seed}

  evaluate_more:
    <<: *evaluate
    matrix:
      variant: ${more_variants}
      seed: ${more_seeds}

  tables:
    cmd: >-
      python -m pedpnp.report.tables --data ${data} --eval eval --out tables
      --metrics metrics/tables.json --paper ${paper_tables} --paper-detection ${paper_detection}
    deps:
      - eval
      - src/pedpnp/report
      - ${paper_tables}
      - ${paper_detection}
    params:
      - data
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
      - src/pedpnp/viz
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
