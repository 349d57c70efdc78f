"""Optuna sweeps over the loss weights, dtheta and the learning rate (``clfnet sweep``, ``make sweep``).

A sweep file (``sweeps/default.yaml``) names the training config every trial starts from, the
search space, the sampler, the pruner, the per-trial budget and the objective. The objective is
a metric that means the same in every trial (closed-loop reach by default, or a validation
metric), never the weighted loss L that alpha, beta and gamma change.

Storage: Optuna's journal file by default (``runs/optuna/journal.log``; safe for several worker
processes on one machine or on a shared file system), or any RDB URL for workers on many
machines (PostgreSQL: ``pip install 'clfnet[postgres]'``), with heartbeats so that a killed
worker's trial is failed after the grace period and retried once by a surviving worker. With the
journal file a worker that starts fails the trials of dead worker processes on its own host
and retries them once. Rerunning the same command resumes the study up to its trial budget; a
failed trial that was retried does not count against the budget, its retry does.

An RDB that stops answering (a restart) is waited for, up to a minute, by every call.

Tracking: one MLflow parent run per study, one child run per trial (params, objective, Optuna
state and trial number); the child's run id is the trial's ``mlflow_run_id`` user attribute.

Which objective finds better controllers (``clfnet sweep --closed-loop N``): every finished
trial's model drives the same N held-out scenes, and each validation metric's Spearman
correlation with the trials' reach and grasp goes into the report.

The package's rooms: ``config`` (the sweep file), ``storage`` (the study's storage and its
checks), ``objective`` (one trial), ``workers`` (the worker loop), ``report`` (the study in MLflow),
``closed_loop`` (the trials in the loop, and the metrics ranked against it).
"""

from clfnet.sweep.closed_loop import closed_loop
from clfnet.sweep.config import SweepConfig, load_sweep
from clfnet.sweep.workers import sweep

__all__ = ["SweepConfig", "closed_loop", "load_sweep", "sweep"]
