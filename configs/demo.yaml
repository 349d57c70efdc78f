# `make demo`: a few CPU epochs of the grasp-target head (the config's defaults) on the small demo
# dataset (runs/demo/data.zarr, 160x120); `make learn-cpu` is the run that servos.
data:
  path: runs/demo/data.zarr
  val_fraction: 0.25
  batch_size: 16
  augment_config: {size: 96, rotation_deg: 0.0, scale: [1.0, 1.0]}
trainer:
  max_epochs: 3
  accelerator: cpu
run:
  experiment: clfnet-demo
  root: runs/demo  # checkpoints and the MLflow store beside the demo's data
  pyfunc: false    # the registered version without its exported pyfunc model (20 s of the 2 minutes)
