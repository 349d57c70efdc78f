# `make sweep`: the grasp head of configs/cpu.yaml (the head that servos) on data/cpu.zarr
# (`make data-cpu`). Searched: the loss weights, dtheta and the learning rate (log-uniform around
# SPEC's alpha 1, beta 6, gamma 0.5, dtheta 0.05 and the recipe's lr 1e-3) and the pose term's
# weight. Budget: 12 trials of 2 epochs on 3,000 of the training samples (42.5 min for the 12 with
# `SWEEP_WORKERS=2`), then 20 episodes each (about 2.2 min of both cores a trial): about 70 min on
# 2 cores (docs/results.md, "The sweep of the grasp head"). No pruner: the closed loop has no
# per-epoch value.
study: clfnet-grasp-reach
base_config: configs/cpu.yaml
# The closed loop itself: over this sweep's 12 trials no validation metric ranked reach (Spearman
# rho with reach in 20 held-out scenes: mse_dV +0.05, cosine -0.06, position error +0.52 at p 0.08;
# only the weighted val/loss, +0.75, which follows beta: docs/results.md). Each trial's last
# checkpoint drives 20 held-out scenes of seed 2 (about 2 min), the scenes of --closed-loop.
objective: closed_loop_reach  # or val/mse_dV | val/mse_V | val/cosine | val/descent_fraction | val/position_error_m | val/yaw_error_deg
episodes: 20
trials: 12
max_epochs: 2           # per-trial budget ...
limit_train: 3000       # ... in epochs and training samples
sampler: tpe
seed: 0
pruner: none            # median | threshold | none
baseline: true          # trial 0 is configs/cpu.yaml's own values: the best is never worse than it
heartbeat_interval: 30  # RDB storage (--storage postgresql://...): a trial's heartbeat, seconds;
grace_period: 120       # a trial silent this long (its worker died) is failed and run again once
space:
  loss.alpha:       {low: 0.25,   high: 4.0}
  loss.beta:        {low: 1.5,    high: 24.0}
  loss.gamma:       {low: 0.1,    high: 2.5}
  loss.dtheta:      {low: 0.0125, high: 0.2}
  loss.pose_weight: {low: 0.25,   high: 4.0}
  optim.lr:         {low: 2.5e-4, high: 2.5e-3}
