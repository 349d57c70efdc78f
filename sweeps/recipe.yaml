# `make sweep-recipe`: a search that can beat `make learn-cpu` (issue 37). Its top rung is the
# recipe itself, configs/learn-grasp-tool.yaml (the Makefile's RECIPE) at its own budget (3 epochs
# on all 9,500 training samples of data/learn.zarr), and trial 0 is the recipe's own values, so the
# study's best is never worse than the recipe at the recipe's budget. Successive halving (Optuna's
# SuccessiveHalvingPruner, reduction factor 3) lets a trial climb only while its reach is in the
# best third of those that reached the rung: each rung trains the trial afresh at its budget and
# drives the held-out scenes of seed 2 (never the reports' seeds 0, 1 and 3). Per trial on a 2-core
# AMD EPYC in float32 (an epoch of all the samples about 900 s; an episode about 10 s on one
# worker): rung 0 about 8 min, rung 1 about 22 min, the top about 63 min; 27 trials, 9 reaching
# rung 1 and 3 the top, are about 27 x 8 + 9 x 22 + 3 x 63 min, 10 h: a study for a GPU or a night
# (`clfnet sweep` says its own estimate before it starts, every trial up every rung: at most).
# Not run yet: docs/results.md, "What 200 paired scenes can detect", says why at this budget.
study: clfnet-grasp-recipe
base_config: configs/learn-grasp-tool.yaml
objective: closed_loop_reach
pruner: halving
reduction_factor: 3
rungs:
  - {max_epochs: 1, limit_train: 3000, episodes: 20}
  - {max_epochs: 3, limit_train: 3000, episodes: 40}
max_epochs: 3           # the top rung: the recipe's own budget ...
limit_train: null       # ... on all its training samples,
episodes: 100           # judged on 100 held-out scenes
trials: 27
sampler: tpe
seed: 0
baseline: true
heartbeat_interval: 30
grace_period: 120
space:
  loss.alpha:       {low: 0.25,   high: 4.0}
  loss.beta:        {low: 1.5,    high: 24.0}
  loss.gamma:       {low: 0.1,    high: 2.5}
  loss.dtheta:      {low: 0.0125, high: 0.2}
  loss.pose_weight: {low: 0.25,   high: 4.0}
  optim.lr:         {low: 2.5e-4, high: 2.5e-3}
