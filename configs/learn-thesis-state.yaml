# `make learn-cpu`, the perception ablation (issue 11): the thesis's head (configs/thesis.yaml) fed
# the true cube poses (3 x 7 numbers and the presence flags) instead of image features. No image
# is read, so it trains in minutes; whatever it cannot learn, perception is not to blame.
base: thesis.yaml
data:
  path: data/learn.zarr
  perception: true_state
  val_fraction: 0.05
  num_workers: 0
trainer:
  max_epochs: 30
  accelerator: cpu
run:
  experiment: clfnet-learn
