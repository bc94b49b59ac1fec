# Metrics as CSV in the run's folder (<output_dir>/csv/version_0/metrics.csv); no MLflow.
# resume=true then finds the run through the run's folder only (hydra.run.dir=<it>).
_target_: lightning.pytorch.loggers.CSVLogger
save_dir: ${paths.output_dir}
name: csv
