"""Training runs: a YAML config, an MLflow-tracked Lightning fit that resumes, the overfit check.

``fit(config)`` validates everything first (dataset, model config, tracking server,
checkpoint), so a bad input fails before anything is written. While it trains, it holds its run
folder's lock: a second fit of the same run is refused. A run's name is derived from its config
unless given, and what running the same command again does depends on how the run ended:

- interrupted (Ctrl-C, SIGTERM, a crash, a killed job, a tracking server that stopped answering):
  it resumes from its ``last.ckpt`` (written at the end of every epoch, and on Ctrl-C or SIGTERM
  where training stopped) and logs into the same MLflow run;
- finished: nothing is trained; :class:`FitResult` (``already_finished``) reports the run, its
  final metrics and checkpoints. A config that asks for more epochs than it ran continues it;
- ``run.fresh`` (``clfnet fit --fresh``): a new MLflow run in a new checkpoint folder
  (``<name>-r2``, ``-r3``, ...); the earlier runs are left as they are. A rerun then concerns the
  newest folder.

What a fit writes besides its checkpoints (MLflow params and datasets, the run record, the
per-sample report, the registered model) is the :class:`~clfnet.lit.lifecycle.RunLifecycle`
callback's; the per-sample tables are :class:`~clfnet.lit.per_sample.PerSampleTables`'s.
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import lightning.pytorch as pl

from clfnet.data.datamodule import ClfDataModule
from clfnet.data.store import StoreError
from clfnet.lit.averaging import WeightEMA
from clfnet.lit.checkpoints import (
    LAST,
    InterruptCheckpoint,
    checkpoint_callbacks,
    checkpoint_hparams,
    choose_run_dir,
    read_checkpoint,
    read_record,
)
from clfnet.lit.config import TrainConfig
from clfnet.lit.lifecycle import RunLifecycle, final_metrics, make_logger, tracking_uri
from clfnet.lit.per_sample import PerSampleTables
from clfnet.locks import exclusive
from clfnet.tracking import HEADLINE_VAL_METRICS, check_tracking, unreachable


# --- fit ----------------------------------------------------------------------------------
class EpochReport(pl.Callback):
    """What a terminal or a job's log shows of a fit: one line at the start and, when there is no
    progress bar, one per epoch with its metrics (the command line silences Lightning's notices)."""

    METRICS = ("train/loss", *HEADLINE_VAL_METRICS)

    def __init__(self, start: str, per_epoch: bool):
        self.start, self.per_epoch, self.started = start, per_epoch, 0.0

    def on_fit_start(self, trainer, module):
        if trainer.is_global_zero:
            epochs = f"epochs {trainer.current_epoch + 1}-{trainer.max_epochs}"
            print(
                f"{self.start}; {sum(p.numel() for p in module.parameters()) / 1e6:.1f} M parameters, {epochs}"
            )

    def on_train_epoch_start(self, trainer, module):
        self.started = time.perf_counter()

    def on_train_epoch_end(self, trainer, module):
        if not (self.per_epoch and trainer.is_global_zero):
            return
        found = {k: float(trainer.callback_metrics[k]) for k in self.METRICS if k in trainer.callback_metrics}
        figures = ", ".join(f"{k} {v:.4g}" for k, v in found.items())
        seconds = time.perf_counter() - self.started
        print(
            f"epoch {trainer.current_epoch + 1}/{trainer.max_epochs}: {figures} ({seconds:.0f} s)", flush=True
        )


class OverfitCheck(pl.Callback):
    """Stops when the epoch training loss has fallen ``factor``-fold; ``passed`` says if it did."""

    def __init__(self, factor: float):
        self.factor, self.curve = factor, []

    def on_train_epoch_end(self, trainer, module):
        loss = trainer.callback_metrics.get("train/loss")
        if loss is None:
            return
        self.curve.append(float(loss))
        if self.passed:
            trainer.should_stop = True

    @property
    def passed(self) -> bool:
        return len(self.curve) > 1 and self.curve[-1] * self.factor <= self.curve[0]


@dataclass
class FitResult:
    run_id: str
    run_name: str
    checkpoint_dir: Path
    best_checkpoint: str | None
    last_checkpoint: str | None
    tracking_uri: str
    global_rank: int = 0  # under DDP every process returns; only rank 0 reports
    curve: list[float] | None = None  # overfit runs: the epoch training losses
    metrics: dict[str, float] = field(default_factory=dict)  # the last epoch's logged metrics
    already_finished: bool = False  # the run had finished before this call, which trained nothing
    epochs: int = 0  # epochs the run has trained


def _finished_result(run_dir: Path, record: dict) -> FitResult:
    """The report of a run that finished before: from its ``run.json``."""
    done = record["finished"]
    last = run_dir / LAST
    return FitResult(
        record["mlflow_run_id"],
        run_dir.name,
        run_dir,
        done.get("best_checkpoint"),
        str(last.resolve()) if last.is_file() else None,
        record["tracking_uri"],
        metrics=done["metrics"],
        already_finished=True,
        epochs=done["epochs"],
    )


def build_module(config: TrainConfig, datamodule: ClfDataModule):
    """The ``ClfLitModule`` of ``config``, trained on ``datamodule``'s dataset."""
    from clfnet.lit.module import ClfLitModule

    return ClfLitModule.from_config(config, datamodule.dataset_config)


def build_trainer(config: TrainConfig, run_dir: Path, logger, callbacks: list) -> pl.Trainer:
    """Lightning's Trainer for ``config``: its precision, devices and batch limits."""
    limits = {
        "limit_train_batches": config.trainer.limit_train_batches,
        "limit_val_batches": 0 if config.overfit else config.trainer.limit_val_batches,
    }
    return pl.Trainer(
        max_epochs=config.trainer.max_epochs,
        accelerator=config.trainer.accelerator,
        devices=config.trainer.devices,
        num_nodes=config.trainer.num_nodes,
        strategy=config.trainer.strategy,
        precision=config.trainer.resolved_precision(config.trainer.uses_gpu()),
        logger=logger,
        callbacks=callbacks,
        default_root_dir=str(run_dir),
        enable_progress_bar=config.trainer.progress_bar,
        enable_model_summary=False,  # EpochReport says the size in one line
        # an overfit run's FinalCheckpoint writes last.ckpt itself: no default ModelCheckpoint beside it
        enable_checkpointing=not config.overfit,
        log_every_n_steps=1,
        deterministic=False,
        **{k: v for k, v in limits.items() if v is not None},
    )


def first_process() -> bool:
    """Whether this is DDP's rank 0 (or the only process): the one that holds the run's lock. The
    ranks come from Lightning's own launcher (LOCAL_RANK, NODE_RANK) or from SLURM's srun
    (SLURM_PROCID), whichever started the processes."""
    return all(int(os.environ.get(key, "0")) == 0 for key in ("LOCAL_RANK", "NODE_RANK", "SLURM_PROCID"))


def fit(config: TrainConfig, extra_callbacks: list | None = None) -> FitResult:
    """Train, resume or report the run of ``config`` (see the module's docstring);
    ``extra_callbacks`` join Lightning's. A second fit of the same run while one trains is refused."""
    datamodule = ClfDataModule(config.data, validation=not config.overfit)
    datamodule.setup()  # checks the dataset before anything is logged
    run_dir = choose_run_dir(config, datamodule.fingerprint["config_hash"])
    record, last = read_record(run_dir), run_dir / LAST
    resume = last.is_file()
    if resume:
        checkpoint_hparams(read_checkpoint(last), last, mode=config.data.mode)  # another mode: refused now
    if record.get("finished") and config.trainer.max_epochs <= record["finished"]["max_epochs"]:
        return _finished_result(run_dir, record)
    pl.seed_everything(config.trainer.seed, workers=True, verbose=False)
    module = build_module(config, datamodule)  # checks the model config: nothing is written before
    config.trainer.resolved_precision(config.trainer.uses_gpu(), say=first_process())  # and the precision
    config.trainer.checked_ema_decay()
    check_tracking(tracking_uri(config))  # a server that does not answer: refused before anything is written
    with exclusive(run_dir / ".lock", f"run {run_dir.name}") if first_process() else contextlib.nullcontext():
        return _train(config, datamodule, module, run_dir, record, resume, extra_callbacks)


def _train(
    config: TrainConfig, datamodule, module, run_dir: Path, record: dict, resume: bool, extra_callbacks
):
    """The part of :func:`fit` that writes: the MLflow run, the checkpoints, the run record."""
    from lightning.pytorch.callbacks import LearningRateMonitor
    from lightning.pytorch.utilities import rank_zero_only

    last = run_dir / LAST
    uri = tracking_uri(config)
    run_id = record.get("mlflow_run_id", config.run.run_id) if resume else config.run.run_id
    logger = make_logger(config, uri, run_id, run_dir.name)
    checkpoints = checkpoint_callbacks(run_dir, bool(config.overfit))
    best = None if config.overfit else checkpoints[0]
    overfit = [OverfitCheck(config.overfit.factor)] if config.overfit else []
    decay = config.trainer.checked_ema_decay()
    averaging = [WeightEMA(decay)] if decay is not None else []
    lifecycle = RunLifecycle(config, datamodule, run_dir, uri, resume, best)
    callbacks = [
        *averaging,  # first: every other callback's validation and checkpoints see the average
        *checkpoints,
        InterruptCheckpoint(run_dir),
        PerSampleTables(config.run.top_k),
        LearningRateMonitor(logging_interval="epoch"),
        EpochReport(
            start_line(config, datamodule, module, run_dir, resume), per_epoch=not config.trainer.progress_bar
        ),
        lifecycle,
        *(extra_callbacks or []),
        *overfit,
    ]
    trainer = build_trainer(config, run_dir, logger, callbacks)
    try:
        trainer.fit(module, datamodule=datamodule, ckpt_path=str(last) if resume else None)
    except BaseException as err:
        stopped = _stopped(err, trainer, logger, uri, run_dir)
        if stopped is err:
            raise
        raise stopped from None
    result = FitResult(
        logger.run_id,
        run_dir.name,
        run_dir,
        lifecycle.best_checkpoint,
        str(last.resolve()) if last.is_file() else None,
        uri,
        rank_zero_only.rank,  # this process's global rank (set by Lightning's launcher)
        metrics=final_metrics(trainer),
        epochs=trainer.current_epoch,
    )
    if overfit:
        result.curve = overfit[0].curve
        if trainer.is_global_zero and not overfit[0].passed:
            logger.experiment.set_tag(logger.run_id, "overfit", "failed")
    return result


def start_line(config: TrainConfig, datamodule, module, run_dir: Path, resume: bool) -> str:
    """What the first line of a fit says: the run, the head, the backbone, the samples."""
    return (
        f"{'resuming' if resume else 'training'} run {run_dir.name}: {config.model.head} head, {config.data.mode}, "
        f"backbone {module.model.init_used}; {len(datamodule.train_indices)} training and "
        f"{len(datamodule.val_indices)} validation samples"
    )


def _stopped(err: BaseException, trainer, logger, uri: str, run_dir: Path) -> BaseException:
    """What a fit that did not finish raises: the MLflow run marked KILLED (Ctrl-C, SIGTERM) or
    FAILED, except where the tracking server stopped answering (the run stays RUNNING, and the
    rerun logs into it again); a DataLoader worker's StoreError as one line."""
    lost = unreachable(err)
    if (
        trainer.is_global_zero and not lost
    ):  # Lightning turns Ctrl-C into SystemExit(1) after a clean shutdown
        killed = isinstance(err, KeyboardInterrupt | SystemExit)
        logger.experiment.set_terminated(logger.run_id, status="KILLED" if killed else "FAILED")
    if lost:
        return RuntimeError(
            f"the MLflow tracking server {uri} stopped answering during training; the checkpoint of "
            f"the last epoch it logged is {run_dir / LAST}: run the same command once the server is "
            f"back to resume in the same MLflow run {logger.run_id}"
        )
    if isinstance(err, StoreError):  # from a DataLoader worker: its traceback is in the message
        return StoreError(
            str(err).strip().splitlines()[-1].removeprefix(f"{StoreError.__module__}.StoreError: ")
        )
    return err
