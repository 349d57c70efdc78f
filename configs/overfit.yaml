# Sanity run (`make overfit`): the thesis's regressor (configs/thesis.yaml, SPEC §6) on one fixed
# batch of 32 samples, no augmentation, no validation; the training loss must fall 100-fold from
# its first epoch (the loss of the untrained network, one step per epoch); stereo, and
# `--set data.mode=mono` for the monocular variant. Small images (80x60 stored, 32x32 network
# input) keep it under a minute per mode on a CPU. lr 1e-3 gets there first: epochs to 100-fold at
# 3e-4 / 1e-3 / 3e-3 were 161 / 121 / 131 (stereo) and 146 / 88 / 110 (mono). The learning rate
# halves when the loss stalls for 10 epochs (with 3 it had decayed to 1e-6 by epoch 100 on 256
# samples and the loss stalled at 84-fold).
base: thesis.yaml
data:
  path: data/overfit-32.zarr       # `make overfit` generates it: 32 samples at 80x60
  val_fraction: 0.0
  limit_train: 32
  batch_size: 32
  num_workers: 0
  in_memory: true
  augment: false
  augment_config: {size: 32}
model: {init: none}
optim: {lr: 1.0e-3, plateau_patience: 10}
trainer:
  max_epochs: 200
  accelerator: cpu
run:
  experiment: clfnet-overfit
overfit: {factor: 100}
