#!/usr/bin/env bash
# The information check (python -m pedpnp.cli.evidence) on the default pipeline's checkpoints of
# two rows, 3 seeds each: every training is dvc.yaml's train stage command at params.yaml's
# defaults. Run from the repository root with .venv on PATH; RESULTS is where the evidence
# files go (default: this folder).
set -euo pipefail
RESULTS=${RESULTS:-docs/results/evidence-cpu-1ep}
python -m pedpnp.simulate data=simtown scale=cpu data.cache_dir=data/simtown-cpu
for row in fcn_coordconv sagnn; do
  for seed in 0 1 2; do
    python -m pedpnp.train +experiment=$row seed=$seed data=simtown scale=cpu trainer.max_epochs=1 \
      curriculum.fit_fraction=0.7 data.cache_dir=data/simtown-cpu experiment_name=pipeline-simtown-cpu \
      hydra.run.dir=runs/$row/seed$seed resume=auto trainer.enable_progress_bar=false
    python -m pedpnp.cli.evidence ckpt=runs/$row/seed$seed/model.ckpt data=simtown scale=cpu \
      data.cache_dir=data/simtown-cpu out_dir=$RESULTS/$row/seed$seed \
      hydra.run.dir=$RESULTS/$row/seed$seed trainer.enable_progress_bar=false
  done
done
