#!/usr/bin/env bash
# Score every finished job of a ucy_holdout sweep folder on its held-out file:
#   bash docs/results/ucy-holdout-cpu/evaluate.sh <sweep folder> <eval folder>
# writes <eval folder>/<experiment>/<held-out file>/metrics.json (skips those already there).
set -euo pipefail
RUNS=$1
EVAL=$2
for job in "$RUNS"/*/; do
  [ -f "$job/model.ckpt" ] || { echo "skip $job: no model.ckpt (not finished)"; continue; }
  holdout=$(sed -n 's/^- +holdout=//p' "$job/.hydra/overrides.yaml")
  exp=$(sed -n 's/^- +experiment=//p' "$job/.hydra/overrides.yaml")
  out="$EVAL/$exp/$holdout"
  [ -f "$out/metrics.json" ] && continue
  python -m pedpnp.evaluate ckpt="$job/model.ckpt" data=ucy scale=cpu +holdout="$holdout" \
    out_dir="$out" log_mlflow=false
done
