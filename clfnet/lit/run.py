"""Training runs: a YAML config, an MLflow-tracked Lightning fit that resumes, the overfit check.

``fit(config)`` validates everything first (dataset, tracking server, checkpoint), so a bad
input fails before anything is written to the tracking store. A run's name is derived from its
config unless given, and what running the same command again does depends on how the run ended:

- interrupted (Ctrl-C, a crash, a killed job): it resumes from its ``last.ckpt``, written at the
  end of every epoch, and logs into the same MLflow run;
- finished: nothing is trained; :class:`FitResult` (``already_finished``) reports the run, its
  final metrics and checkpoints. A config that asks for more epochs than it ran continues it;
- ``run.fresh`` (``clfnet fit --fresh``): a new MLflow run in a new checkpoint folder
  (``<name>-r2``, ``-r3``, ...); the earlier runs are left as they are. A rerun then concerns the
  newest folder.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import os
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import lightning.pytorch as pl
import torch

import clfnet
from clfnet.data.config import build, load_yaml, merge
from clfnet.data.datamodule import ClfDataModule, DataConfig

DEFAULT_ROOT = "runs"


@dataclass
class ModelConfig:
    head: str = "thesis"  # thesis (SPEC §6's FC head, the reproduction) | grasp (cube poses -> exact cLf)
    pool: str = "avg"  # avg (the thesis's) | spatial_softmax (keypoints, for locating small cubes)
    trunk_size: int | None = None  # grasp head: the ResNet sees the input downsampled to this side
    init: str = "auto"  # imagenet | none | auto
    weights_path: str | None = None


@dataclass
class LossConfig:
    alpha: float = 1.0
    beta: float = 6.0
    gamma: float = 0.5
    dtheta: float = 0.05
    pose_weight: float = 1.0  # grasp head: weight of the direct pose term (position, rays, yaw, presence)
    yaw_clf_gradient: bool = False  # grasp head: let the V/dV loss's gradient reach the yaw code too


@dataclass
class OptimConfig:
    lr: float = 5e-4
    plateau_factor: float = 0.5
    plateau_patience: int = 5


@dataclass
class TrainerConfig:
    max_epochs: int = 50
    accelerator: str = "auto"
    devices: int | str = 1
    strategy: str = "auto"
    num_nodes: int = 1
    precision: str | None = None  # None: bf16-mixed on a GPU, 32-true on the CPU
    seed: int = 0
    channels_last: bool = True
    limit_train_batches: float | int | None = None
    limit_val_batches: float | int | None = None
    progress_bar: bool = True


@dataclass
class RunConfig:
    experiment: str = "clfnet"
    name: str | None = None  # default: <mode>-<hash of the config>
    root: str = DEFAULT_ROOT  # checkpoints and (for the embedded store) the MLflow database and artifacts
    tracking_uri: str | None = None  # default: $MLFLOW_TRACKING_URI, else sqlite:///<root>/mlflow.db
    top_k: int = 20  # worst validation samples recorded per epoch
    fresh: bool = False  # a new run (MLflow run and checkpoint folder) even if this config's exists
    run_id: str | None = None  # log into this existing MLflow run (a sweep's child run)


@dataclass
class OverfitConfig:
    factor: float = 100.0  # the training loss must fall this much from its first-epoch value


@dataclass
class TrainConfig:
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    run: RunConfig = field(default_factory=RunConfig)
    overfit: OverfitConfig | None = None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def fingerprint(self) -> str:
        d = self.to_dict()
        d["run"] = {
            k: v for k, v in d["run"].items() if k in ("experiment",)
        }  # where it goes is not what it is
        del d["trainer"]["progress_bar"]  # nor how it is shown
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    def run_name(self, dataset_hash: str = "") -> str:
        """``run.name``, else ``<head>-<mode>-<hash of this config and of the dataset's config>``: a run
        resumes only with the same config on the same data (a regenerated dataset starts anew)."""
        digest = hashlib.sha256((self.fingerprint() + dataset_hash).encode()).hexdigest()
        return self.run.name or f"{self.model.head}-{self.data.mode}-{digest[:10]}"


def base_run_dir(config: TrainConfig, dataset_hash: str | None = None) -> Path:
    """``<root>/checkpoints/<run name>``: the checkpoint folder of the first run of ``config``."""
    if dataset_hash is None:
        from clfnet.data import store

        dataset_hash = store.fingerprint(store.open_store(config.data.path))["config_hash"]
    return Path(config.run.root) / "checkpoints" / config.run_name(dataset_hash)


def run_checkpoint_dirs(base: Path) -> list[Path]:
    """The checkpoint folders that exist of the runs whose first is ``base``, oldest first:
    ``base``, then ``<base>-r2``, ``-r3``, ... (the fresh runs)."""
    numbered = {}
    for path in base.parent.glob(glob.escape(base.name) + "-r*"):
        number = path.name[len(base.name) + 2 :]
        if number.isdigit() and path.is_dir():
            numbered[int(number)] = path
    return ([base] if base.is_dir() else []) + [numbered[n] for n in sorted(numbered)]


def run_checkpoint_dir(config: TrainConfig, dataset_hash: str | None = None) -> Path:
    """Where the newest run of ``config`` keeps its checkpoints (where its first would, if none)."""
    base = base_run_dir(config, dataset_hash)
    dirs = run_checkpoint_dirs(base)
    return dirs[-1] if dirs else base


#: The run folder rank 0 chose, for the DDP processes Lightning starts by rerunning the command
#: (by then rank 0 has made a fresh run's folder, and they would choose the next one).
RUN_DIR_ENV = "CLFNET_RUN_DIR"


def _next_run_dir(dirs: list[Path], base: Path) -> Path:
    """The folder of a fresh run after ``dirs`` (those of the same config, oldest first)."""
    if not dirs:
        return base
    number = 1 if dirs[-1] == base else int(dirs[-1].name.rsplit("-r", 1)[1])
    return base.parent / f"{base.name}-r{number + 1}"


def load_config(path: str | os.PathLike | None = None, overrides: dict | None = None) -> TrainConfig:
    """A TrainConfig from a YAML file (optional) with nested ``overrides`` applied on top."""
    data = load_yaml(path) if path is not None else {}
    return build(TrainConfig, merge(data, overrides or {}))


def flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def git_commit() -> str:
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain"], cwd=here, capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    if sha.returncode != 0:
        return "unknown"
    return sha.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


# --- tracking ----------------------------------------------------------------------------------
def resolve_tracking_uri(explicit: str | None = None, root: str | os.PathLike = DEFAULT_ROOT) -> str:
    """``explicit``, else ``$MLFLOW_TRACKING_URI``, else the embedded ``sqlite:///<root>/mlflow.db``."""
    uri = explicit or os.environ.get("MLFLOW_TRACKING_URI")
    if uri:
        return uri
    return f"sqlite:///{Path(root).resolve() / 'mlflow.db'}"


def tracking_uri(config: TrainConfig) -> str:
    return resolve_tracking_uri(config.run.tracking_uri, config.run.root)


def check_tracking(uri: str, timeout: float = 5.0) -> None:
    """Fail fast (seconds, not minutes of retries) when a tracking server does not answer."""
    if not uri.startswith(("http://", "https://")):
        return
    import urllib.error
    import urllib.request

    try:
        urllib.request.urlopen(f"{uri.rstrip('/')}/health", timeout=timeout)
    except (urllib.error.URLError, OSError) as err:
        raise ValueError(
            f"the MLflow tracking server {uri} does not answer ({err}); start it or unset MLFLOW_TRACKING_URI"
        ) from None


def experiment_id(client, name: str, uri: str) -> str:
    """The id of MLflow experiment ``name``, made if missing (artifacts beside an SQLite store)."""
    experiment = client.get_experiment_by_name(name)
    if experiment is not None:
        return experiment.experiment_id
    artifacts = None
    if uri.startswith("sqlite:///"):
        artifacts = (Path(uri[len("sqlite:///") :]).parent / "artifacts").as_uri()
    return client.create_experiment(name, artifact_location=artifacts)


def make_logger(config: TrainConfig, uri: str, run_id: str | None, run_name: str):
    from lightning.pytorch.loggers import MLFlowLogger

    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "20")
    check_tracking(uri)
    artifacts = None
    if uri.startswith("sqlite:"):
        artifacts = (Path(config.run.root).resolve() / "artifacts").as_uri()
        Path(config.run.root).mkdir(parents=True, exist_ok=True)
    return MLFlowLogger(
        experiment_name=config.run.experiment,
        run_name=run_name,
        tracking_uri=uri,
        artifact_location=artifacts,
        run_id=run_id,
        log_model=True,
    )


# --- checkpoints ----------------------------------------------------------------------------------
def read_checkpoint(path: str | os.PathLike) -> dict:
    """A Lightning checkpoint read safely (``weights_only=True``)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(
            f"{path} is not a readable clfnet checkpoint ({type(err).__name__}: {err})"
        ) from None


def checkpoint_hparams(ckpt: dict, path, mode: str | None = None) -> dict:
    """A checkpoint's ClfLitModule hyperparameters, refusing one of another mode than ``mode``."""
    hparams = ckpt.get("hyper_parameters")
    if not isinstance(hparams, dict) or "mode" not in hparams:
        raise ValueError(f"{path} has no clfnet hyperparameters: not a ClfLitModule checkpoint")
    from clfnet.lit.module import HEADS
    from clfnet.models.encoder import PERCEPTIONS, POOLS

    for key, known, default in (("head", HEADS, "thesis"), ("pool", POOLS, "avg"),
                                ("perception", PERCEPTIONS, "images")):  # fmt: skip
        if hparams.get(key, default) not in known:
            raise ValueError(
                f"{path} is a checkpoint of {key} {hparams[key]!r}, which this clfnet does not know "
                f"({', '.join(known)}): evaluate it with the clfnet version that trained it"
            )
    if mode is not None and hparams["mode"] != mode:
        raise ValueError(f"{path} is a {hparams['mode']} checkpoint; a {mode} model was asked for")
    return hparams


def load_module(path: str | os.PathLike, mode: str | None = None):
    """The ``ClfLitModule`` of a checkpoint, refusing one of another mode than ``mode``."""
    from clfnet.lit.module import ClfLitModule

    ckpt = read_checkpoint(path)
    hparams = checkpoint_hparams(ckpt, path, mode)
    module = ClfLitModule(**{**hparams, "init": "none", "weights_path": None})
    # Checkpoints from before the pooling option kept the backbone and its norm on the model itself.
    renamed = {
        "model.backbone.": "model.encoder.backbone.",
        "model.feature_norm.": "model.encoder.feature_norm.",
    }
    state = {}
    for key, value in ckpt["state_dict"].items():
        old = next((o for o in renamed if key.startswith(o)), None)
        state[renamed[old] + key[len(old) :] if old else key] = value
    module.load_state_dict(state)
    return module


# --- fit ----------------------------------------------------------------------------------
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


def _finished_result(run_dir: Path, state: dict) -> FitResult:
    """The report of a run that finished before: from its ``run.json``."""
    done = state["finished"]
    last = run_dir / "last.ckpt"
    return FitResult(
        state["mlflow_run_id"],
        run_dir.name,
        run_dir,
        done.get("best_checkpoint"),
        str(last) if last.is_file() else None,
        state["tracking_uri"],
        metrics=done["metrics"],
        already_finished=True,
        epochs=done["epochs"],
    )


def _checkpoint_callbacks(run_dir: Path, overfit: bool) -> list:
    """``last.ckpt`` at the end of every epoch (what an interrupted run resumes from) and, unless
    overfitting (no validation), ``best-epoch=NNN.ckpt`` by ``val/mse_dV``. Two callbacks: one
    with a monitor and ``save_last`` writes ``last.ckpt`` only in the epochs that improve."""
    from lightning.pytorch.callbacks import ModelCheckpoint

    last = ModelCheckpoint(dirpath=run_dir, filename="last", save_top_k=1, enable_version_counter=False)
    if overfit:
        return [last]
    best = ModelCheckpoint(dirpath=run_dir, filename="best-{epoch:03d}", monitor="val/mse_dV", mode="min")
    return [best, last]


def fit(config: TrainConfig, extra_callbacks: list | None = None) -> FitResult:
    """Train, resume or report the run of ``config`` (see the module's docstring);
    ``extra_callbacks`` join Lightning's."""
    from lightning.pytorch.callbacks import LearningRateMonitor
    from lightning.pytorch.trainer.states import TrainerStatus
    from lightning.pytorch.utilities import rank_zero_only

    from clfnet.lit.module import ClfLitModule

    datamodule = ClfDataModule(config.data)  # checks the dataset before anything is logged
    base = base_run_dir(config, datamodule.fingerprint["config_hash"])
    dirs = run_checkpoint_dirs(base)
    run_dir = dirs[-1] if dirs else base
    if config.run.fresh and dirs:
        run_dir = _next_run_dir(dirs, base)
    if int(os.environ.get("LOCAL_RANK", "0")) > 0 and RUN_DIR_ENV in os.environ:
        run_dir = Path(os.environ[RUN_DIR_ENV])  # a DDP process Lightning started: its rank 0's choice
    os.environ[RUN_DIR_ENV] = str(run_dir)  # inherited by the processes trainer.fit starts
    run_name = run_dir.name
    state_file = run_dir / "run.json"
    state = json.loads(state_file.read_text()) if state_file.is_file() else {}
    last = run_dir / "last.ckpt"
    resume = last.is_file()
    if resume:
        checkpoint_hparams(read_checkpoint(last), last, mode=config.data.mode)  # another mode: refused now
    finished = state.get("finished")
    if finished and config.trainer.max_epochs <= finished["max_epochs"]:
        return _finished_result(run_dir, state)
    run_id = state.get("mlflow_run_id", config.run.run_id) if resume else config.run.run_id
    pl.seed_everything(config.trainer.seed, workers=True, verbose=False)
    module = ClfLitModule(
        mode=config.data.mode,
        head=config.model.head,
        pool=config.model.pool,
        trunk_size=config.model.trunk_size,
        perception=config.data.perception,
        init=config.model.init,
        weights_path=config.model.weights_path,
        **dataclasses.asdict(config.loss),
        **dataclasses.asdict(config.optim),
        plateau_monitor="train/loss" if config.overfit else "val/loss",
        top_k=config.run.top_k,
        channels_last=config.trainer.channels_last,
        image_size=config.data.augment_config.size,
        dataset=datamodule.dataset_config.to_dict(),
    )
    uri = tracking_uri(config)
    logger = make_logger(config, uri, run_id, run_name)
    gpu = torch.cuda.is_available() and config.trainer.accelerator in ("auto", "gpu", "cuda")
    precision = config.trainer.precision or ("bf16-mixed" if gpu else "32-true")
    callbacks = [
        *_checkpoint_callbacks(run_dir, bool(config.overfit)),
        LearningRateMonitor(logging_interval="epoch"),
    ]
    callbacks.extend(extra_callbacks or [])
    overfit = OverfitCheck(config.overfit.factor) if config.overfit else None
    if overfit is not None:
        callbacks.append(overfit)
    limits = {k: v for k, v in (("limit_train_batches", config.trainer.limit_train_batches),
                                ("limit_val_batches", config.trainer.limit_val_batches)) if v is not None}  # fmt: skip
    if config.overfit:
        limits["limit_val_batches"] = 0
    trainer = pl.Trainer(
        max_epochs=config.trainer.max_epochs,
        accelerator=config.trainer.accelerator,
        devices=config.trainer.devices,
        num_nodes=config.trainer.num_nodes,
        strategy=config.trainer.strategy,
        precision=precision,
        logger=logger,
        callbacks=callbacks,
        default_root_dir=str(run_dir),
        enable_progress_bar=config.trainer.progress_bar,
        log_every_n_steps=1,
        deterministic=False,
        **limits,
    )
    if trainer.is_global_zero:
        record = flatten(config.to_dict())
        record.update(
            {
                "dataset.path": str(Path(config.data.path).resolve()),
                **{f"dataset.{k}": v for k, v in datamodule.fingerprint.items()},
                **{f"dataset.{k}": v for k, v in datamodule.dataset_config.clf_scales.items()},
                "dataset.train_samples": len(datamodule.train_indices),
                "dataset.val_samples": len(datamodule.val_indices),
                "backbone_init": module.model.init_used,
                "device": torch.cuda.get_device_name() if gpu else "cpu",
                "precision": precision,
                "git_commit": git_commit(),
                "clfnet_version": clfnet.__version__,
                "torch_version": torch.__version__,
                "world_size": trainer.world_size,
            }
        )
        if not resume:
            logger.log_hyperparams({k: ("None" if v is None else v) for k, v in record.items()})
        run_dir.mkdir(parents=True, exist_ok=True)
        state_file.write_text(json.dumps({"mlflow_run_id": logger.run_id, "tracking_uri": uri}))
        logger.experiment.set_tag(logger.run_id, "checkpoint_dir", str(run_dir.resolve()))
    try:
        trainer.fit(module, datamodule=datamodule, ckpt_path=str(last) if resume else None)
    except BaseException as err:
        if trainer.is_global_zero:  # Lightning turns Ctrl-C into SystemExit(1) after a clean shutdown
            killed = isinstance(err, KeyboardInterrupt | SystemExit)
            logger.experiment.set_terminated(logger.run_id, status="KILLED" if killed else "FAILED")
        raise
    best = None if config.overfit else (callbacks[0].best_model_path or None)
    result = FitResult(
        logger.run_id,
        run_name,
        run_dir,
        best,
        str(last) if last.is_file() else None,
        uri,
        rank_zero_only.rank,  # this process's global rank (set by Lightning's launcher)
        epochs=trainer.current_epoch,
    )
    result.metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}
    if trainer.is_global_zero and trainer.state.status == TrainerStatus.FINISHED:
        finished = {"epochs": result.epochs, "max_epochs": config.trainer.max_epochs,
                    "metrics": result.metrics, "best_checkpoint": best}  # fmt: skip
        state_file.write_text(
            json.dumps({"mlflow_run_id": logger.run_id, "tracking_uri": uri, "finished": finished})
        )
    if overfit is not None:
        result.curve = overfit.curve
        if trainer.is_global_zero and not overfit.passed:
            logger.experiment.set_tag(logger.run_id, "overfit", "failed")
    return result
