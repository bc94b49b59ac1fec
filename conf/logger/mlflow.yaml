# MLflow >= 3.13 refuses plain file stores: runs go to a SQLite database, artifacts beside it.
_target_: lightning.pytorch.loggers.MLFlowLogger
experiment_name: ${experiment_name}
tracking_uri: sqlite:///${oc.env:PEDPNP_MLFLOW_DIR,${hydra:runtime.cwd}}/mlflow.db
artifact_location: ${oc.env:PEDPNP_MLFLOW_DIR,${hydra:runtime.cwd}}/mlartifacts
log_model: true
