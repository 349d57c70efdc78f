# The randomised recipe (configs/learn-grasp-randomized.yaml: the tool-keypoint head on
# data/randomized.zarr) with its targets in the cameras each sample was rendered with (issue 35,
# section 2; model.seen_cameras): every keypoint, the tool's included, is trained onto where the
# turned and moved rig sees the cube, and the position is trained as the calibrated cameras cast
# those pixels, so that the head need not read the rig's error from the image. In the loop the
# error is the correction's to supply: drive it with `--calibration tool`. The tool glimpse is
# trained with 4 px of jitter (model.tool_jitter), the tool keypoint's own error, not the cubes' 1.5.
base: learn-grasp-randomized.yaml
model:
  seen_cameras: true
  # the tool's keypoint is off by 3-4 px (the cubes' by 1): its locator learns to undo that much
  tool_jitter: 4.0
