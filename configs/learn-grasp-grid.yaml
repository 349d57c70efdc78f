# The tool-keypoint grasp head (configs/learn-grasp-tool.yaml) with its cube glimpses' features
# pooled to a 3x3 grid instead of one average (model.glimpse_grid), so that the yaw MLP sees where
# in the patch the cube's edges turn. Issue 37: 13 of the tool recipe's 16 estimate misses on 200
# held-out scenes (seeds 0 and 1) had the position within the reach test and the yaw outside it.
base: learn-grasp-tool.yaml
model:
  glimpse_grid: 3
