# The tool-keypoint grasp head (configs/learn-grasp-tool.yaml) with its learning rate annealed:
# from 1e-3 to 0 along a cosine over its 3 epochs, every step (`optim.schedule: cosine`), instead
# of held at 1e-3 (the plateau schedule never halves it in 3 epochs). The same data, the same
# steps, the same time: issue 37's lever that costs nothing. Measured on an AMD EPYC in float32:
# 83% and 88% of seeds 0 and 1 against the recipe's 87% and 89% (-2.5, p = 0.42; docs/results.md).
base: learn-grasp-tool.yaml
optim:
  schedule: cosine
