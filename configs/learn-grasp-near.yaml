# The tool-keypoint grasp head (configs/learn-grasp-tool.yaml) trained on data/near.zarr
# (configs/data/near.yaml: the near half of the tool poses within |N(0, 7.5 cm)| of a cube instead
# of 15 cm), the learning curve's "samples where the last 2 cm are decided" point (issue 37).
base: learn-grasp-tool.yaml
data:
  path: data/near.zarr
