# The tool-keypoint grasp head (configs/learn-grasp-tool.yaml) trained on scenes off the table's
# plane (issue 36): data/offplane.zarr, 10,000 samples of configs/data/offplane.yaml (half the
# cubes on blocks up to 40 mm, a third of the layouts stacked, the table within 3 cm), made by
# `clfnet generate --config configs/data/offplane.yaml --out data/offplane.zarr --samples 10000
# --seed 0 --width 256 --height 192`. The keypoints are trained onto each cube's image wherever
# it is and the cLf term takes the true heights, so the geometry that gives the loop its heights
# (`--geometry triangulated` or `fitted`) finds raised cubes with keypoints trained on them.
base: learn-grasp-tool.yaml
data:
  path: data/offplane.zarr
