# The reproduction of the thesis's set-up (SPEC §6-§8): its stereo ResNet18 Siamese regressor
# (global average pooling, FC 2048-1024-7) on the default dataset (`make data`; validation = its
# last 1/15, 10,000 of 150,000), for a GPU: `make train CONFIG=configs/thesis.yaml`. The loss
# (alpha 1, beta 6, gamma 0.5, dtheta 0.05), the optimiser (lr 5e-4 halved after 5 stalled epochs),
# 50 epochs and the thesis's augmentation are the config's defaults; init auto: ImageNet weights
# when in torchvision's cache, else random. It reaches 1% of held-out scenes at the CPU scale
# (docs/results.md); configs/default.yaml is the grasp head that servos. Mono: `--set data.mode=mono`.
data:
  num_workers: 4
model:
  head: thesis
  pool: avg
  refine: false
