# The tool-keypoint grasp head (configs/learn-grasp-tool.yaml) trained on tables off their config
# height (issue 36): data/table.zarr, 10,000 samples of configs/data/table.yaml (each sample's table
# within 3 cm of the config's), made by `clfnet generate --config configs/data/table.yaml --out
# data/table.zarr --samples 10000 --seed 0 --width 256 --height 192`. Each view's keypoints are
# trained onto the cube's image at whatever height its table stands (models/grasp_loss.py
# `ray_targets`), so the loop's `--geometry fitted`, which casts the rays at the table height the
# pair measures, places cubes with keypoints that have seen tables that high and that low.
base: learn-grasp-tool.yaml
data:
  path: data/table.zarr
