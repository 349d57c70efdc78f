# `make learn-cpu`, the grasp-target head (SPEC §6, issue 11): configs/default.yaml's recipe on
# data/learn.zarr (10,000 samples at 256x192), on this 2-core CPU. The input is 256x256; the
# ResNet sees it at 128x128 and the cube glimpses (yaw, presence) are cut from the 256 input,
# where a cube is about 8 pixels wide (4 at 128).
# refine (issue 22, the default): each cube's glimpse finds the cube's centre in itself (a
# soft-argmax) and the refined points place the position: 0.57 px against the keypoints' 0.98 on
# validation, and the closed loop reaches 88% of seed 0's held-out scenes against 72%. precision
# auto: bf16-mixed on an AMX CPU (1.8x the float32 epoch rate), float32 where there is no bf16.
base: default.yaml
data:
  path: data/learn.zarr
  val_fraction: 0.05
  batch_size: 32
  num_workers: 2
optim: {plateau_patience: 1}
trainer:
  max_epochs: 3
  accelerator: cpu
run:
  experiment: clfnet-learn
