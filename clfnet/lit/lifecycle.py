"""What a fit writes besides its checkpoints, as a Lightning callback (:class:`RunLifecycle`):

- at its start, on rank 0: a new run's MLflow params (the config, the dataset's fingerprint, the
  commit: :func:`run_params`) and dataset inputs, the run record ``run.json`` (which MLflow run
  the folder's checkpoints belong to: a rerun logs into it again) and the run's
  ``checkpoint_dir`` tag;
- at a finished end (not an interrupted or failed one), on rank 0: the per-sample report
  (:func:`log_report`), the registered model version (:func:`register_model`; not for an overfit
  check or a sweep's trial) and the finished record (epochs, final metrics, best checkpoint),
  which makes a rerun report the run instead of training it.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import lightning.pytorch as pl
import torch

import clfnet
from clfnet.data.datamodule import ClfDataModule
from clfnet.lit.checkpoints import LAST, write_record
from clfnet.lit.config import TrainConfig
from clfnet.tracking import Tracking, flatten, git_commit, resolve_tracking_uri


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


def exported_pyfunc(module, dataset, path: Path) -> Path | None:
    """The MLflow pyfunc model of a finished run's module at ``path`` (:func:`clfnet.export.save_pyfunc`),
    or None, with a one-line warning, where it cannot be exported: the checkpoint is then
    registered alone."""
    import copy

    from clfnet.export import save_pyfunc

    try:
        return save_pyfunc(copy.deepcopy(module).cpu(), dataset, path)
    except Exception as err:
        warnings.warn(
            f"the pyfunc model was not exported ({type(err).__name__}: {err}); the checkpoint is registered alone",
            stacklevel=2,
        )
        return None


def register_model(
    config: TrainConfig, client, run_id: str, run_dir: Path, module, datamodule, metrics: dict
) -> None:
    """A finished run's ``last.ckpt`` (the weights ``module`` holds at the end) as a version of its
    registered model (:func:`clfnet.lineage.register`), carrying its MLflow pyfunc model where
    ``run.pyfunc``. A failure only warns: the training is done."""
    import tempfile

    from clfnet.lineage import register
    from clfnet.lit.checkpoints import weights_sha256

    with tempfile.TemporaryDirectory() as tmp:
        pyfunc = (
            exported_pyfunc(module, datamodule.dataset_config, Path(tmp) / "pyfunc")
            if config.run.pyfunc
            else None
        )
        try:
            version = register(
                client,
                run_id,
                run_dir / LAST,
                head=config.model.head,
                mode=config.data.mode,
                weights=weights_sha256(module.state_dict()),
                dataset_digest=datamodule.digest,
                metrics=metrics,
                pyfunc=pyfunc,
            )
            print(f"registered as models:/{version.name}/{version.version}")
        except Exception as err:
            warnings.warn(
                f"run {run_id} was not registered as a model ({type(err).__name__}: {err})", stacklevel=2
            )


def final_metrics(trainer: pl.Trainer) -> dict[str, float]:
    """The last epoch's logged metrics (every scalar Lightning holds)."""
    return {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}


class RunLifecycle(pl.Callback):
    """The run's MLflow params, datasets and record at its start; its report, registered version
    and finished record at a finished end (see the module's docstring). ``best``: the callback
    that keeps the best checkpoint (None for an overfit check, which keeps only ``last.ckpt``)."""

    def __init__(self, config: TrainConfig, datamodule, run_dir: Path, uri: str, resume: bool, best=None):
        self.config, self.datamodule, self.run_dir, self.uri = config, datamodule, run_dir, uri
        self.resume, self.best = resume, best

    def on_fit_start(self, trainer, module):
        if not trainer.is_global_zero:
            return
        logger = trainer.logger
        if not self.resume:
            logger.log_hyperparams(run_params(self.config, self.datamodule, module, trainer))
            log_datasets(logger.experiment, logger.run_id, self.config, self.datamodule)
        write_record(self.run_dir, logger.run_id, self.uri)
        logger.experiment.set_tag(logger.run_id, "checkpoint_dir", str(self.run_dir.resolve()))

    def on_fit_end(self, trainer, module):
        if not trainer.is_global_zero:
            return
        logger, metrics = trainer.logger, final_metrics(trainer)
        if not self.config.overfit:
            log_report(logger.run_id, self.uri, self.run_dir, self.config.run.top_k)
            if self.config.run.register:
                register_model(
                    self.config,
                    logger.experiment,
                    logger.run_id,
                    self.run_dir,
                    module,
                    self.datamodule,
                    metrics,
                )
        finished = {
            "epochs": trainer.current_epoch,
            "max_epochs": self.config.trainer.max_epochs,
            "metrics": metrics,
            "best_checkpoint": self.best_checkpoint,
        }
        write_record(self.run_dir, logger.run_id, self.uri, finished)

    @property
    def best_checkpoint(self) -> str | None:
        return (self.best.best_model_path or None) if self.best is not None else None
