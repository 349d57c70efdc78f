# CPU-sized training: `make data-cpu` (2,000 samples at 160x120), 112x112 network input.
# Stereo; the monocular variant (left camera only) is `--set data.mode=mono`.
data:
  path: data/cpu.zarr
  mode: stereo
  val_fraction: 0.1
  batch_size: 32
  num_workers: 2
  augment: true
  augment_config: {size: 112}
model: {init: auto}
trainer:
  max_epochs: 10
  accelerator: cpu
run:
  experiment: clfnet-cpu
