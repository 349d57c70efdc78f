# make learn-cpu's grasp head (configs/learn-grasp.yaml) with a tool keypoint (issue 35): each
# view's 4th keypoint, refined by a glimpse of its own, is trained onto where the calibrated camera
# sees the tool (forward kinematics of the joint angles). The closed loop can then correct each
# camera's calibration from the arm it sees (`--calibration tool` on `clfnet evaluate` and
# `clfnet robustness`): the rotation that takes the seen tool's ray to the calibrated one's is
# applied to the cubes' rays.
base: learn-grasp.yaml
model:
  tool_keypoint: true
