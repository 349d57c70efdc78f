# The thesis's set-up (SPEC §6-§8): stereo ResNet18 Siamese regressor on the default dataset
# (`make data`); the monocular variant (left camera only) is `--set data.mode=mono`.
data:
  path: data/default.zarr      # `make data`; validation = its last 1/15 (10,000 of 150,000)
  mode: stereo
  batch_size: 64
  num_workers: 4
  augment: true
model:
  init: auto                   # ImageNet weights when in torchvision's cache, else random
loss: {alpha: 1.0, beta: 6.0, gamma: 0.5, dtheta: 0.05}
optim: {lr: 5.0e-4, plateau_factor: 0.5, plateau_patience: 5}
trainer:
  max_epochs: 50
  accelerator: auto            # bf16 autocast on a GPU
run:
  experiment: clfnet
