# The reproduction of the thesis's set-up (SPEC §6-§8): its stereo ResNet18 Siamese regressor (global
# average pooling, FC 2048-1024-7) on the default dataset (`make data`), for a GPU:
# `make train CONFIG=configs/thesis.yaml`. It reaches 1% of held-out scenes at the CPU scale
# (docs/results.md); configs/default.yaml is the grasp head that servos. Mono: `--set data.mode=mono`.
data:
  path: data/default.zarr      # `make data`; validation = its last 1/15 (10,000 of 150,000)
  mode: stereo
  batch_size: 64
  num_workers: 4
  augment: true
model:
  head: thesis
  pool: avg
  refine: false
  init: auto                   # ImageNet weights when in torchvision's cache, else random
loss: {alpha: 1.0, beta: 6.0, gamma: 0.5, dtheta: 0.05}
optim: {lr: 5.0e-4, plateau_factor: 0.5, plateau_patience: 5}
trainer:
  max_epochs: 50
  accelerator: auto            # bf16 autocast on a GPU
run:
  experiment: clfnet
