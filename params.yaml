# The paper-tables pipeline (dvc.yaml). `dvc repro` reads these; change one and only the stages
# that depend on it rerun. See docs/results.md.
#
# scale: a conf/scale option. `cpu` trains each run for `epochs` on a 2-core CPU; `smoke` is the
# same pipeline in minutes (the test suite runs it with two experiments and two seeds).
# The default is 40 runs of 1 epoch, 80 optimiser steps each; on 2 CPU cores it takes more than
# 2.5 h (measured stage times: docs/results/pipeline-simtown-cpu-1ep); raise `epochs` for
# better-trained rows.
scale: cpu
epochs: 1
# Scheduled sampling (curriculum=paper, every row but sagnn_no_ss): the ground-truth share is fitted
# to each run so that it reaches 0 at this fraction of the run's optimiser steps; the rest of the run
# trains on detections only, as the paper's "trained to convergence ... by using only detections".
ss_fit_fraction: 0.7
# data: simtown (built in; the paper's four ATG4D tables) or nuscenes (your copy, found through
# PEDPNP_NUSCENES_ROOT; the supplement's nuScenes comparison and detection AP at 0.5/1/2/4 m).
data: simtown
# The paper's numbers, for the reference columns of every table (packaged with pedpnp; README there).
paper_tables: src/pedpnp/resources/paper/paper_tables.csv
paper_detection: src/pedpnp/resources/paper/paper_detection_nuscenes.csv
# conf/experiment options (`+experiment=<name>`); each is one row of one of the paper's tables
# (src/pedpnp/report/spec.py; tables may share a row), and together they are exactly the tables'
# rows (tests/unit/runs/test_experiments.py). `experiments` train with every seed in `seeds`,
# `more_experiments` with `more_seeds` (the λ and scheduled-sampling rows: fewer seeds buy the main
# and ablation tables their third).
seeds: [0, 1, 2]
experiments:
  # ablation ladder (sagnn also closes the main table and is every other table's "Ours")
  - fcn
  - fcn_coordconv
  - sagnn_no_scene
  - sagnn_no_s2a
  - sagnn
  # the five baselines over the same backbone and detector
  - spagnn
  - multipath
  - drfnet
  - stgat
  - social_stgcnn
more_seeds: [0, 1]
more_experiments:
  # multi-task weights (λ1..λ4); the default (1, 1, 1, 0.5) is `sagnn`
  - sagnn_w1-1-1-1
  - sagnn_w1-1-0.5-1
  - sagnn_w1-1-2-1
  - sagnn_w1-1-1-2
  # scheduled sampling: without it (detections from the start); `sagnn` is the "with SS" row
  - sagnn_no_ss
