# MLflow >= 3.13 refuses plain file stores: runs go to a SQLite database, artifacts beside it.
# Lightning's MLFlowLogger that keeps training when the store is down (offline log in
# fallback_dir; pedpnp-mlflow-import puts it into MLflow later). `pedpnp.train` adds the run's
# tags, name and, when resuming, its run id and folder.
_target_: pedpnp.runs.logger.ResilientMLFlowLogger
experiment_name: ${experiment_name}
tracking_uri: sqlite:///${paths.mlflow_dir}/mlflow.db
artifact_location: ${paths.mlflow_dir}/mlartifacts
log_model: true
fallback_dir: ${paths.output_dir}
