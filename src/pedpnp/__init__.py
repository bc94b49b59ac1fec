"""pedpnp: joint pedestrian perception and prediction (SA-GNN) as an experiment platform."""

import os as _os

# MLflow's usage telemetry stays off (it writes into $HOME and sends usage data) unless the user
# asks for it with PEDPNP_MLFLOW_TELEMETRY=1, or sets MLflow's own MLFLOW_DISABLE_TELEMETRY.
if _os.environ.get("PEDPNP_MLFLOW_TELEMETRY", "0") != "1":
    _os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
