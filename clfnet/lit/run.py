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

A finished fit ends by logging its per-sample report into its MLflow run (:func:`log_report`).
"""

from __future__ import annotations

import contextlib
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import lightning.pytorch as pl
import torch

import clfnet
from clfnet.data.datamodule import ClfDataModule
from clfnet.data.store import StoreError
from clfnet.lit.checkpoints import (
    LAST,
    InterruptCheckpoint,
    checkpoint_callbacks,
    checkpoint_hparams,
    choose_run_dir,
    read_checkpoint,
    read_record,
    write_record,
)
from clfnet.lit.config import TrainConfig
from clfnet.lit.per_sample import PerSampleTables
from clfnet.locks import exclusive
from clfnet.tracking import (
    HEADLINE_VAL_METRICS,
    Tracking,
    check_tracking,
    flatten,
    git_commit,
    resolve_tracking_uri,
    unreachable,
)


# --- tracking ----------------------------------------------------------------------------------
def tracking_uri(config: TrainConfig) -> str:
    return resolve_tracking_uri(config.run.tracking_uri, config.run.root)


def make_logger(config: TrainConfig, uri: str, run_id: str | None, run_name: str):
    from lightning.pytorch.loggers import MLFlowLogger

    Tracking(uri).experiment(config.run.experiment)  # checks the store; its artifacts beside an SQLite one
    return MLFlowLogger(
        experiment_name=config.run.experiment,
        run_name=run_name,
        tracking_uri=uri,
        run_id=run_id,
        log_model=True,
    )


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


def run_params(config: TrainConfig, datamodule: ClfDataModule, module, trainer: pl.Trainer) -> dict:
    """What produced a run, as MLflow params: the config, the dataset's fingerprint, the commit."""
    from lightning.pytorch.accelerators import CUDAAccelerator

    gpu = isinstance(trainer.accelerator, CUDAAccelerator)
    record = flatten(config.to_dict())
    record.update(
        {
            "dataset.path": str(Path(config.data.path).resolve()),
            "dataset.digest": datamodule.digest,
            **{f"dataset.{k}": v for k, v in datamodule.fingerprint.items()},
            **{f"dataset.{k}": v for k, v in datamodule.dataset_config.clf_scales.items()},
            "dataset.train_samples": len(datamodule.train_indices),
            "dataset.val_samples": len(datamodule.val_indices),
            "backbone_init": module.model.init_used,
            "device": torch.cuda.get_device_name() if gpu else "cpu",
            "precision": trainer.precision,
            "git_commit": git_commit(),
            "clfnet_version": clfnet.__version__,
            "torch_version": torch.__version__,
            "world_size": trainer.world_size,
        }
    )
    return {k: ("None" if v is None else v) for k, v in record.items()}


def log_report(run_id: str, uri: str, run_dir: Path, k: int) -> None:
    """The per-sample report of a finished run into the run, where the MLflow UI shows it
    (``report/per_sample_report.html``, ``report/worst_samples.png``). A failure only warns: the
    training is done, and ``clfnet inspect RUN_ID`` builds the report later."""
    from clfnet.report import inspect_run

    try:
        inspect_run(run_id, uri, run_dir / "per_sample_report.html", k)
    except Exception as err:
        warnings.warn(
            f"the per-sample report of run {run_id} was not built ({type(err).__name__}: {err}); "
            f"`clfnet inspect {run_id}` builds it later",
            stacklevel=2,
        )


def log_datasets(client, run_id: str, config: TrainConfig, datamodule: ClfDataModule) -> None:
    """The samples a run trains on and, unless it is an overfit check, validates on, as its MLflow
    dataset inputs (the UI's Datasets column; ``clfnet inspect`` names them)."""
    from clfnet.lineage import log_inputs, store_dataset

    inputs = [(store_dataset(config.data.path, datamodule.train_indices), "training")]
    if not config.overfit:
        val = store_dataset(config.data.val_path or config.data.path, datamodule.val_indices)
        inputs.append((val, "validation"))
    log_inputs(client, run_id, inputs)


def register_model(
    config: TrainConfig, client, run_id: str, run_dir: Path, module, digest: str, metrics: dict
) -> None:
    """A finished run's ``last.ckpt`` (the weights ``module`` holds at the end) as a version of its
    registered model (:func:`clfnet.lineage.register`). A failure only warns: the training is done."""
    from clfnet.lineage import register
    from clfnet.lit.checkpoints import weights_sha256

    try:
        version = register(
            client,
            run_id,
            run_dir / LAST,
            head=config.model.head,
            mode=config.data.mode,
            weights=weights_sha256(module.state_dict()),
            dataset_digest=digest,
            metrics=metrics,
        )
        print(f"registered as models:/{version.name}/{version.version}")
    except Exception as err:
        warnings.warn(
            f"run {run_id} was not registered as a model ({type(err).__name__}: {err})", stacklevel=2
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
    check_tracking(tracking_uri(config))  # a server that does not answer: refused before anything is written
    with exclusive(run_dir / ".lock", f"run {run_dir.name}") if first_process() else contextlib.nullcontext():
        return _train(config, datamodule, module, run_dir, record, resume, extra_callbacks)


def _train(
    config: TrainConfig, datamodule, module, run_dir: Path, record: dict, resume: bool, extra_callbacks
):
    """The part of :func:`fit` that writes: the run record, the MLflow run, the checkpoints."""
    from lightning.pytorch.callbacks import LearningRateMonitor
    from lightning.pytorch.trainer.states import TrainerStatus
    from lightning.pytorch.utilities import rank_zero_only

    last = run_dir / LAST
    uri = tracking_uri(config)
    run_id = record.get("mlflow_run_id", config.run.run_id) if resume else config.run.run_id
    logger = make_logger(config, uri, run_id, run_dir.name)
    checkpoints = checkpoint_callbacks(run_dir, bool(config.overfit))
    overfit = [OverfitCheck(config.overfit.factor)] if config.overfit else []
    start = (
        f"{'resuming' if resume else 'training'} run {run_dir.name}: {config.model.head} head, {config.data.mode}, "
        f"backbone {module.model.init_used}; {len(datamodule.train_indices)} training and "
        f"{len(datamodule.val_indices)} validation samples"
    )
    report = EpochReport(start, per_epoch=not config.trainer.progress_bar)
    callbacks = [
        *checkpoints,
        InterruptCheckpoint(run_dir),
        PerSampleTables(config.run.top_k),
        LearningRateMonitor(logging_interval="epoch"),
        report,
        *(extra_callbacks or []),
        *overfit,
    ]
    trainer = build_trainer(config, run_dir, logger, callbacks)
    if trainer.is_global_zero:
        if not resume:
            logger.log_hyperparams(run_params(config, datamodule, module, trainer))
            log_datasets(logger.experiment, logger.run_id, config, datamodule)
        write_record(run_dir, logger.run_id, uri)
        logger.experiment.set_tag(logger.run_id, "checkpoint_dir", str(run_dir.resolve()))
    try:
        trainer.fit(module, datamodule=datamodule, ckpt_path=str(last) if resume else None)
    except BaseException as err:
        lost = unreachable(err)
        if (
            trainer.is_global_zero and not lost
        ):  # Lightning turns Ctrl-C into SystemExit(1) after a clean shutdown
            killed = isinstance(err, KeyboardInterrupt | SystemExit)
            logger.experiment.set_terminated(logger.run_id, status="KILLED" if killed else "FAILED")
        if lost:  # the MLflow run stays RUNNING: the rerun logs into it again
            raise RuntimeError(
                f"the MLflow tracking server {uri} stopped answering during training; the checkpoint of "
                f"the last epoch it logged is {run_dir / LAST}: run the same command once the server is "
                f"back to resume in the same MLflow run {logger.run_id}"
            ) from None
        if isinstance(err, StoreError):  # from a DataLoader worker: its traceback is in the message
            raise StoreError(
                str(err).strip().splitlines()[-1].removeprefix(f"{StoreError.__module__}.StoreError: ")
            ) from None
        raise
    best = None if config.overfit else (checkpoints[0].best_model_path or None)
    result = FitResult(
        logger.run_id,
        run_dir.name,
        run_dir,
        best,
        str(last.resolve()) if last.is_file() else None,
        uri,
        rank_zero_only.rank,  # this process's global rank (set by Lightning's launcher)
        epochs=trainer.current_epoch,
    )
    result.metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}
    if trainer.is_global_zero and trainer.state.status == TrainerStatus.FINISHED and not config.overfit:
        log_report(logger.run_id, uri, run_dir, config.run.top_k)
        if config.run.register:
            register_model(
                config, logger.experiment, logger.run_id, run_dir, module, datamodule.digest, result.metrics
            )
    if trainer.is_global_zero and trainer.state.status == TrainerStatus.FINISHED:
        finished = {
            "epochs": result.epochs,
            "max_epochs": config.trainer.max_epochs,
            "metrics": result.metrics,
            "best_checkpoint": best,
        }
        write_record(run_dir, logger.run_id, uri, finished)
    if overfit:
        result.curve = overfit[0].curve
        if trainer.is_global_zero and not overfit[0].passed:
            logger.experiment.set_tag(logger.run_id, "overfit", "failed")
    return result
