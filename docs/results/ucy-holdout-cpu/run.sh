#!/usr/bin/env bash
# UCY leave-one-file-out at scale=cpu (3 epochs, seed 0) for fcn, sagnn, multipath: train the 18
# runs, score each checkpoint on its held-out file, build the table. From the repository root:
#   bash docs/results/ucy-holdout-cpu/run.sh
# RUNS / EVAL / OUT choose the folders; EPOCHS the epochs per run.
set -euo pipefail
RUNS=${RUNS:-multirun/ucy-holdout}
EVAL=${EVAL:-eval-holdout}
OUT=${OUT:-docs/results/ucy-holdout-cpu}
EPOCHS=${EPOCHS:-3}
python -m pedpnp.train -m data=ucy scale=cpu trainer.max_epochs="$EPOCHS" +sweep=ucy_holdout \
  hydra.sweep.dir="$RUNS"
bash "$(dirname "$0")/evaluate.sh" "$RUNS" "$EVAL"
python -m pedpnp.cli.holdout --eval "$EVAL" --out "$OUT"
