# Sanity run (`make overfit`): 256 samples, no augmentation; the training loss must fall 100-fold
# from its first-epoch value; stereo, and `--set data.mode=mono` for the monocular variant. Small
# images (80x60 stored, 32x32 network input) keep it to minutes on a CPU; the learning rate halves
# when the training loss stalls for 10 epochs (with 3 it had decayed to 1e-6 by epoch 100 and the
# loss stalled at 84-fold).
data:
  path: data/overfit-32.zarr       # `make overfit` generates it: 32 samples at 80x60
  mode: stereo
  val_fraction: 0.0
  val_path: data/overfit-32.zarr   # unused: overfit runs skip validation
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
