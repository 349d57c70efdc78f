# `make train`: the grasp-target head (SPEC §6, issue 11) at the thesis's scale, for a GPU: the
# recipe `make learn-cpu` found on the CPU (stereo, spatial-softmax keypoints refined in each
# cube's glimpse, the config's defaults; 256 input, the ResNet at 128, no geometric augmentation,
# lr 1e-3 halved when validation stalls), on the default dataset (`make data`: 140,000 training +
# 10,000 validation samples at 320x240). Scaled for a GPU: batch 64 (the default; twice the CPU's
# 32, which an H100 holds many times over; lr unchanged, as the CPU's 1e-3 already sits at the top
# of what the sweep searches), 8 loader workers (a GPU trains several hundred samples/s and one
# CPU loader worker delivers about 54, docs/scaling.md), bf16 autocast, and 10 epochs of 14 times
# the CPU's data (3 epochs of 9,500 there) with patience 2. configs/learn-grasp.yaml starts from
# here and states what the CPU changes; the thesis's own set-up, the reproduction, is
# configs/thesis.yaml. Mono: `--set data.mode=mono`. `clfnet config show configs/default.yaml`
# prints every value and where it comes from.
data:
  num_workers: 8
  # Geometric augmentation is off: a +-3 degree turn of the image moves a cube 1-2 px (1-2 cm on
  # the table) while its position label stays, and this head's labels are positions. Photometric stays.
  augment_config: {size: 256, rotation_deg: 0.0, scale: [1.0, 1.0]}
model: {trunk_size: 128}
optim: {lr: 1.0e-3, plateau_patience: 2}
trainer:
  max_epochs: 10
  precision: auto              # bf16-mixed on a GPU or an AMX CPU, else 32-true
