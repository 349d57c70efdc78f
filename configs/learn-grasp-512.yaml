# The tool recipe (configs/learn-grasp-tool.yaml) at twice the pixels: data/learn512.zarr (the
# recipe's 10,000 samples of seed 0 rendered at 512x384: `make data-learn512`; all of it in one go:
# `make learn-cpu RECIPE=configs/learn-grasp-512.yaml LEARN_DATA=data-learn512`), a 512 input and
# 48-pixel glimpses (model.glimpse_pixels), so that each glimpse covers the image the recipe's
# 24 pixels cover at 256 at twice its resolution. The ResNet still sees the input at 128, so
# only the glimpses (presence, yaw, the refined centres) see the finer pixels. Issue 37: the
# recipe's estimate misses are the yaw's tail, and a cube is 5-7 pixels wide at 256.
# tool_jitter is in input pixels: twice the recipe's 1.5 (the cubes' jitter scales by itself).
base: learn-grasp-tool.yaml
data:
  path: data/learn512.zarr
  augment_config: {size: 512}
model:
  glimpse_pixels: 48
  tool_jitter: 3.0
