# The tool recipe (configs/learn-grasp-tool.yaml) at 1.5 times the pixels, the learning curve's
# point between the recipe's 256 and configs/learn-grasp-512.yaml (issue 37): data/learn384.zarr
# (the recipe's 10,000 samples of seed 0 rendered at 384x288: `clfnet generate --out
# data/learn384.zarr --samples 10000 --seed 0 --width 384 --height 288 --workers 2`), a 384 input
# and 36-pixel glimpses, each covering the image the recipe's 24 pixels cover at 256. The ResNet
# still sees the input at 128. The renders cost 2.25 times the recipe's, not the 512's 4 times.
# tool_jitter is in input pixels: 1.5 times the recipe's 1.5.
base: learn-grasp-tool.yaml
data:
  path: data/learn384.zarr
  augment_config: {size: 384}
model:
  glimpse_pixels: 36
  tool_jitter: 2.25
