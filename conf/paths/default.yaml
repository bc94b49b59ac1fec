# Where a run reads and writes; the other YAMLs refer to these instead of repeating the
# environment look-ups. Override one for a run (paths.mlflow_dir=/srv/mlflow) or set the
# environment variable (PEDPNP_MLFLOW_DIR, PEDPNP_CACHE).
root_dir: ${hydra:runtime.cwd}            # the folder the command was started in
output_dir: ${hydra:runtime.output_dir}   # this run's folder (hydra.run.dir / the sweep subdir)
cache_dir: ${oc.env:PEDPNP_CACHE,.cache}  # simulated / preprocessed frames
mlflow_dir: ${oc.env:PEDPNP_MLFLOW_DIR,${paths.root_dir}}  # mlflow.db and mlartifacts/
