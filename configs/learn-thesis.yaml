# `make learn-cpu`, the thesis's head (configs/thesis.yaml, the reproduction) on data/learn.zarr at
# 112x112 input, with the thesis's augmentation. Two epochs: it is evaluated, not tuned, here (the
# CPU budget goes to the grasp head).
base: thesis.yaml
data:
  path: data/learn.zarr
  val_fraction: 0.05
  batch_size: 32
  num_workers: 2
  augment_config: {size: 112}
trainer:
  max_epochs: 2
  accelerator: cpu
run:
  experiment: clfnet-learn
