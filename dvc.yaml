# The paper's tables and figures from nothing: `dvc repro` (params in params.yaml).
# simulate -> train (experiment x seed) -> evaluate (experiment x seed) -> tables, figures.
# A train stage fits only (test=false); its evaluate stage tests the checkpoint, once.
# `train_more` / `evaluate_more` are the same stages over `more_experiments` x `more_seeds`.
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
      experiment: ${experiments}
      seed: ${seeds}
    cmd: >-
      python -m pedpnp.train +experiment=${item.experiment} seed=${item.seed} data=${data} scale=${scale}
      trainer.max_epochs=${epochs} curriculum.fit_fraction=${ss_fit_fraction}
      data.cache_dir=data/${data}-${scale}
      experiment_name=pipeline-${data}-${scale} hydra.run.dir=runs/${item.experiment}/seed${item.seed}
      resume=auto test=false
    deps:
      - data/${data}-${scale}
      - src/pedpnp
      - conf
    params:
      - data
      - scale
      - epochs
      - ss_fit_fraction
    outs:  # persist: a killed stage's checkpoints stay for resume=auto to continue
      - runs/${item.experiment}/seed${item.seed}:
          persist: true

  train_more:  # the same stage for the rows that get fewer seeds (params.yaml)
    <<: *train
    matrix:
      experiment: ${more_experiments}
      seed: ${more_seeds}

  evaluate: &evaluate
    matrix:
      experiment: ${experiments}
      seed: ${seeds}
    cmd: >-
      python -m pedpnp.evaluate +experiment=${item.experiment} ckpt=runs/${item.experiment}/seed${item.seed}/model.ckpt
      data=${data} scale=${scale} data.cache_dir=data/${data}-${scale}
      'metrics.ap_thresholds=[0.3,0.5,1.0,2.0,4.0]' out_dir=eval/${item.experiment}/seed${item.seed}
      log_mlflow=false hydra.run.dir=eval/${item.experiment}/seed${item.seed}
    deps:
      - data/${data}-${scale}
      - runs/${item.experiment}/seed${item.seed}/model.ckpt
      - src/pedpnp
      - conf
    params:
      - data
      - scale
    outs:
      - eval/${item.experiment}/seed${item.seed}

  evaluate_more:
    <<: *evaluate
    matrix:
      experiment: ${more_experiments}
      seed: ${more_seeds}

  tables:
    cmd: >-
      python -m pedpnp.cli.tables --data ${data} --eval eval --out tables
      --metrics metrics/tables.json --paper ${paper_tables} --paper-detection ${paper_detection}
    deps:
      - eval
      - src/pedpnp/report
      - src/pedpnp/cli/tables.py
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
    cmd: python -m pedpnp.cli.figures --eval eval --out figures
    deps:
      - eval
      - src/pedpnp/report
      - src/pedpnp/cli/figures.py
      - src/pedpnp/viz
    outs:
      - figures:
          cache: false

plots:  # one line per experiment: scene precision-recall at the final future step
  - figures/pr_main:
      x: recall
      y: precision
      template: linear
  - figures/pr_ablation:
      x: recall
      y: precision
      template: linear
