# `make train`: the grasp-target head (SPEC §6, issue 11) at the thesis's scale, for a GPU: the
# recipe `make learn-cpu` found on the CPU (configs/learn-grasp.yaml: stereo, spatial-softmax
# keypoints refined in each cube's glimpse, 256 input, the ResNet at 128, no geometric
# augmentation, lr 1e-3 halved when validation stalls), on the default dataset (`make data`:
# 140,000 training + 10,000 validation samples at 320x240). Scaled for a GPU: batch 64 (twice the
# CPU's 32, which an H100 holds many times over; lr unchanged, as the CPU's 1e-3 already sits at the
# top of what the sweep searches), 8 loader workers (a GPU trains several hundred samples/s and one
# CPU loader worker delivers about 54, docs/scaling.md), bf16 autocast, and 10 epochs of 14 times
# the CPU's data (3 epochs of 9,500 there) with patience 2. The thesis's own set-up, the
# reproduction, is configs/thesis.yaml. Mono: `--set data.mode=mono`.
data:
  path: data/default.zarr
  mode: stereo
  batch_size: 64
  num_workers: 8
  augment: true
  augment_config: {size: 256, rotation_deg: 0.0, scale: [1.0, 1.0]}
model: {head: grasp, pool: spatial_softmax, trunk_size: 128, refine: true, init: auto}
loss: {pose_weight: 1.0}
optim: {lr: 1.0e-3, plateau_patience: 2}
trainer:
  max_epochs: 10
  accelerator: auto
  precision: auto              # bf16-mixed on a GPU or an AMX CPU, else 32-true
run:
  experiment: clfnet
