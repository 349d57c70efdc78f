# The tool-keypoint grasp head (configs/learn-grasp-tool.yaml) on three times the distinct samples
# for a third of the epochs: data/learn30k.zarr (30,000 samples at 256x192, made by
# `clfnet generate --out data/learn30k.zarr --samples 30000 --seed 0 --width 256 --height 192`),
# 1 epoch, so the same number of steps as the recipe's 3 epochs on 10,000 (issue 37's learning
# curve: is the head limited by its samples or by its steps?). The plateau schedule keeps the lr
# at 1e-3 through both.
base: learn-grasp-tool.yaml
data:
  path: data/learn30k.zarr
trainer:
  max_epochs: 1
