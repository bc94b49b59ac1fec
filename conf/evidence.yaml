# `python -m pedpnp.cli.evidence ckpt=<checkpoint>`: the information check of the detector's
# evidence below the operating point (src/pedpnp/cli/evidence.py). Everything else as evaluate.yaml.
defaults:
  - evaluate
  - _self_

evidence:
  # spreading speeds (m/s): step t's disc has radius speed * t * dt
  speeds: [0.0, 0.7, 1.4, 2.1]
  # weights w of the noisy-or 1 - (1 - P_agg)(1 - min(1, w E))
  weights: [0.25, 0.5, 1.0, 2.0, 4.0]
  # the control: the same evidence moved this far along x
  shift_m: 8.0

hydra:
  run:
    dir: outputs/evidence/${now:%Y-%m-%d_%H-%M-%S.%f}
