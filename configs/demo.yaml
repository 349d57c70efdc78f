# `make demo`: a few CPU epochs on the small demo dataset (runs/demo/data.zarr, 160x120).
data:
  path: runs/demo/data.zarr
  mode: stereo
  val_fraction: 0.25
  batch_size: 16
  num_workers: 2
  augment: true
  augment_config: {size: 64}
model: {init: auto}
trainer:
  max_epochs: 3
  accelerator: cpu
run:
  experiment: clfnet-demo
