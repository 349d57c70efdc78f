# make learn-cpu's tool recipe (configs/learn-grasp-tool.yaml) with a moving average of its weights
# (issue 37): the model is the average over about the last 200 steps (two thirds of an epoch)
# rather than the last step's weights, which two training seeds took from 93% to 86% reach of the
# same scenes (docs/results.md, "the yardstick").
base: learn-grasp-tool.yaml
trainer:
  ema_decay: 0.995
