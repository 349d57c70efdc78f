# `make sweep`: the loss weights, dtheta and the learning rate, log-uniform around SPEC's defaults
# (alpha 1, beta 6, gamma 0.5, dtheta 0.05, lr 5e-4), on the CPU-sized data (`make data-cpu`).
study: clfnet-default
base_config: configs/cpu.yaml
objective: val/mse_dV   # val/mse_dV | val/mse_V | val/cosine | val/descent_fraction | closed_loop_reach
trials: 20
max_epochs: 3           # per-trial budget
limit_train: 1000       # training samples per trial
sampler: tpe
seed: 0
pruner: median          # median | threshold | none
pruner_startup_trials: 3
pruner_warmup_epochs: 1
heartbeat_interval: 30  # RDB storage (--storage postgresql://...): a trial's heartbeat, seconds;
grace_period: 120       # a trial silent this long (its worker died) is failed and run again once
space:
  loss.alpha:  {low: 0.25,   high: 4.0}
  loss.beta:   {low: 1.5,    high: 24.0}
  loss.gamma:  {low: 0.1,    high: 2.5}
  loss.dtheta: {low: 0.0125, high: 0.2}
  optim.lr:    {low: 1.0e-4, high: 2.5e-3}
