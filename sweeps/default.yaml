# `make sweep`: the grasp head of configs/cpu.yaml (the head that servos) on data/cpu.zarr
# (`make data-cpu`). Searched: the loss weights, dtheta and the learning rate (log-uniform around
# SPEC's alpha 1, beta 6, gamma 0.5, dtheta 0.05 and the recipe's lr 1e-3) and the pose term's
# weight. Budget: 12 trials of 2 epochs on 3,000 of the training samples, about an hour on 2 cores with
# `SWEEP_WORKERS=2` (docs/results.md, "The sweep of the grasp head"). No pruner: with 2 epochs the
# median pruner could only stop a trial at its last epoch.
study: clfnet-grasp
base_config: configs/cpu.yaml
objective: val/mse_dV   # val/loss | val/mse_dV | val/mse_V | val/cosine | val/descent_fraction | val/position_error_m | val/yaw_error_deg | closed_loop_reach
trials: 12
max_epochs: 2           # per-trial budget ...
limit_train: 3000       # ... in epochs and training samples
sampler: tpe
seed: 0
pruner: none            # median | threshold | none
heartbeat_interval: 30  # RDB storage (--storage postgresql://...): a trial's heartbeat, seconds;
grace_period: 120       # a trial silent this long (its worker died) is failed and run again once
space:
  loss.alpha:       {low: 0.25,   high: 4.0}
  loss.beta:        {low: 1.5,    high: 24.0}
  loss.gamma:       {low: 0.1,    high: 2.5}
  loss.dtheta:      {low: 0.0125, high: 0.2}
  loss.pose_weight: {low: 0.25,   high: 4.0}
  optim.lr:         {low: 2.5e-4, high: 2.5e-3}
