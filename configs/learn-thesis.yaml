# `make learn-cpu`, the thesis's head (SPEC §6, the reproduction): stereo ResNet18, global average
# pooling, FC 2048-1024-7, the thesis's augmentation, on data/learn.zarr at 112x112 input.
# Two epochs: it is evaluated, not tuned, here (the CPU budget goes to the grasp head).
data:
  path: data/learn.zarr
  mode: stereo
  val_fraction: 0.05
  batch_size: 32
  num_workers: 2
  augment: true
  augment_config: {size: 112}
model: {head: thesis, pool: avg, refine: false, init: auto}
trainer:
  max_epochs: 2
  accelerator: cpu
run:
  experiment: clfnet-learn
