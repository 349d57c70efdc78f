# `make train-cpu` and the base of `make sweep`: the grasp-target head of configs/learn-grasp.yaml
# (the recipe that servos) on the CPU-sized data/cpu.zarr (`make data-cpu`: 4,000 samples at
# 256x192, the resolution the recipe's glimpses are cut at), 5 epochs (about 10 minutes here).
# Stereo; the monocular variant (left camera only) is `--set data.mode=mono`.
data:
  path: data/cpu.zarr
  mode: stereo
  val_fraction: 0.1
  batch_size: 32
  num_workers: 2
  augment: true
  augment_config: {size: 256, rotation_deg: 0.0, scale: [1.0, 1.0]}
model: {head: grasp, pool: spatial_softmax, trunk_size: 128, refine: true, init: auto}
loss: {pose_weight: 1.0}
optim: {lr: 1.0e-3, plateau_patience: 1}
trainer:
  max_epochs: 5
  accelerator: cpu
  precision: auto
run:
  experiment: clfnet-cpu
