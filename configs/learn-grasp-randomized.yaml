# The tool-keypoint grasp head (configs/learn-grasp-tool.yaml) trained in a randomised lab (issue 35,
# section 2): data/randomized.zarr, 10,000 samples of configs/data/randomized.yaml (the rig off by
# up to 1 degree and 10 mm, the table within 2 cm, the light turned and dimmed, other paint,
# distractors, pixel noise), made by `clfnet generate --config configs/data/randomized.yaml --out
# data/randomized.zarr --samples 10000 --seed 0 --width 256 --height 192`. The labels and the
# keypoints' targets are those of the config's calibration, so the head is asked to find the cubes
# where the calibrated cameras would see them, whatever the lab did to the images.
base: learn-grasp-tool.yaml
data:
  path: data/randomized.zarr
