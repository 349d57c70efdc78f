# `make train-cpu` and the base of `make sweep`: the grasp-target head of configs/learn-grasp.yaml
# (the recipe that servos) on the CPU-sized data/cpu.zarr (`make data-cpu`: 4,000 samples at
# 256x192, the resolution the recipe's glimpses are cut at), 5 epochs (about 10 minutes here).
# Stereo; the monocular variant (left camera only) is `--set data.mode=mono`.
base: learn-grasp.yaml
data:
  path: data/cpu.zarr
  val_fraction: 0.1
trainer:
  max_epochs: 5
run:
  experiment: clfnet-cpu
