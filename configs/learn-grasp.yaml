# `make learn-cpu`, the grasp-target head (SPEC §6, issue 11): stereo, spatial-softmax keypoints,
# on data/learn.zarr (10,000 samples at 256x192), on this 2-core CPU. The input is 256x256; the
# ResNet sees it at 128x128 and the cube glimpses (yaw, presence) are cut from the 256 input,
# where a cube is about 8 pixels wide (4 at 128).
# refine (issue 22): each cube's glimpse finds the cube's centre in itself (a soft-argmax) and the
# refined points place the position: 0.57 px against the keypoints' 0.98 on validation, and the
# closed loop reaches 88% of seed 0's held-out scenes against 72%. precision auto: bf16-mixed on
# this CPU's AMX (1.8x the float32 epoch rate), float32 where there is no bf16.
# Geometric augmentation is off: a +-3 degree turn of the image moves a cube 1-2 px (1-2 cm on the
# table) while its position label stays, and this head's labels are positions. Photometric stays.
data:
  path: data/learn.zarr
  mode: stereo
  val_fraction: 0.05
  batch_size: 32
  num_workers: 2
  augment: true
  augment_config: {size: 256, rotation_deg: 0.0, scale: [1.0, 1.0]}
model: {head: grasp, pool: spatial_softmax, trunk_size: 128, init: auto, refine: true}
loss: {pose_weight: 1.0}
optim: {lr: 1.0e-3, plateau_patience: 1}
trainer:
  max_epochs: 3
  accelerator: cpu
  precision: auto
run:
  experiment: clfnet-learn
