"""The checkpoint folder of a training run, the one place that knows its layout.

``<run.root>/checkpoints/<run name>/`` holds:

- ``run.json``: ``{"mlflow_run_id", "tracking_uri"}``, and ``"finished"`` (epochs, max_epochs,
  the final metrics, the best checkpoint) once the run has finished;
- ``last.ckpt``: written at the end of every epoch, what an interrupted run resumes from;
- ``best-epoch=NNN.ckpt``: the best epoch by ``val/mse_dV`` (none for an overfit run).

A fresh run of the same config (``run.fresh``) gets ``<run name>-r2``, ``-r3``, ...; "latest"
means the ``last.ckpt`` of the run whose ``run.json`` was written last.
"""

from __future__ import annotations

import glob
import json
import os
import re
from pathlib import Path

import lightning.pytorch as pl
import torch

from clfnet import migrations
from clfnet.lit.config import TrainConfig, load_config

RECORD = "run.json"
LAST = "last.ckpt"
BEST = "best-{epoch:03d}"  # Lightning's filename pattern: best-epoch=007.ckpt

#: The run folder rank 0 chose, for the DDP processes Lightning starts by rerunning the command
#: (by then rank 0 has made a fresh run's folder, and they would choose the next one).
RUN_DIR_ENV = "CLFNET_RUN_DIR"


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


def _next_run_dir(dirs: list[Path], base: Path) -> Path:
    """The folder of a fresh run after ``dirs`` (those of the same config, oldest first)."""
    if not dirs:
        return base
    number = 1 if dirs[-1] == base else int(dirs[-1].name.rsplit("-r", 1)[1])
    return base.parent / f"{base.name}-r{number + 1}"


def choose_run_dir(config: TrainConfig, dataset_hash: str) -> Path:
    """The checkpoint folder of a fit of ``config``: its newest run's, a new one for ``run.fresh``,
    and in a DDP process that Lightning started, the folder its rank 0 chose."""
    if int(os.environ.get("LOCAL_RANK", "0")) > 0 and RUN_DIR_ENV in os.environ:
        return Path(os.environ[RUN_DIR_ENV])
    base = base_run_dir(config, dataset_hash)
    dirs = run_checkpoint_dirs(base)
    run_dir = (_next_run_dir(dirs, base) if config.run.fresh else dirs[-1]) if dirs else base
    os.environ[RUN_DIR_ENV] = str(run_dir)  # inherited by the processes trainer.fit starts
    return run_dir


def read_record(run_dir: Path) -> dict:
    """A run folder's ``run.json`` (``{}`` when it has none yet)."""
    path = Path(run_dir) / RECORD
    return json.loads(path.read_text()) if path.is_file() else {}


def write_record(run_dir: Path, run_id: str, uri: str, finished: dict | None = None) -> None:
    record = {"mlflow_run_id": run_id, "tracking_uri": uri}
    if finished is not None:
        record["finished"] = finished
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    partial = Path(run_dir) / f"{RECORD}.partial"  # replaced whole: a reader or a crash never sees half
    partial.write_text(json.dumps(record))
    os.replace(partial, Path(run_dir) / RECORD)


def training_run_id(checkpoint: str | os.PathLike) -> str | None:
    """The MLflow run that wrote ``checkpoint`` (from its folder's ``run.json``), if known."""
    return read_record(Path(checkpoint).parent).get("mlflow_run_id")


def latest_checkpoint(root: str = "runs") -> str:
    """``last.ckpt`` of the training run that started, resumed or finished last under
    ``<root>/checkpoints`` (each of those rewrites the run's ``run.json``)."""
    runs = sorted(Path(root, "checkpoints").glob(f"*/{RECORD}"), key=lambda p: p.stat().st_mtime)
    found = [p.parent / LAST for p in runs if (p.parent / LAST).is_file()]
    if not found:
        raise ValueError(f"no checkpoint under {root}/checkpoints: train one first (make train-cpu)")
    return str(found[-1])


def resolve_checkpoint(spec: str) -> str:
    """A checkpoint path, ``latest``, or a training config file (the last checkpoint of its run)."""
    if spec == "latest":
        return latest_checkpoint()
    if spec.endswith((".yaml", ".yml")):
        last = run_checkpoint_dir(load_config(spec)) / LAST
        if not last.is_file():
            raise ValueError(
                f"the run of {spec} has no checkpoint yet ({last}): train it first (clfnet fit --config {spec})"
            )
        return str(last)
    return str(Path(spec))


def checkpoint_callbacks(run_dir: Path, overfit: bool) -> list:
    """``last.ckpt`` at the end of every epoch (what an interrupted run resumes from) and
    ``best-epoch=NNN.ckpt`` by ``val/mse_dV``. Two callbacks: one with a monitor and ``save_last``
    writes ``last.ckpt`` only in the epochs that improve. An overfit run is a check that is never
    resumed and has no validation: its ``last.ckpt`` is written once, when training ends."""
    from lightning.pytorch.callbacks import ModelCheckpoint

    if overfit:
        return [FinalCheckpoint(run_dir)]
    last = ModelCheckpoint(
        dirpath=run_dir, filename=Path(LAST).stem, save_top_k=1, enable_version_counter=False
    )
    best = ModelCheckpoint(dirpath=run_dir, filename=BEST, monitor="val/mse_dV", mode="min")
    return [best, last]


class FinalCheckpoint(pl.Callback):
    """``last.ckpt`` once, when training ends. The thesis head's, with Adam's state, is 187 MB:
    written every epoch it took 22 of an overfit run's 32 s of training (40 epochs of 8 samples)."""

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / LAST

    def on_train_end(self, trainer, module):
        trainer.save_checkpoint(self.path)


class InterruptCheckpoint(pl.Callback):
    """Ctrl-C or SIGTERM (Lightning turns it into ``SIGTERMException`` at the next batch): ``last.ckpt``
    of where training is, mid-epoch included, so that rerunning the command resumes from there.
    Written beside and renamed into place: a second signal cannot leave a half-written file. An
    error is not a stop: its state may be what went wrong, and the last epoch's checkpoint stays.
    (A tracking server that stops answering fails the logging of an epoch's metrics; the epoch's
    ``last.ckpt`` is written before them, so the rerun trains that epoch again and logs it.)

    A stop inside an epoch's validation (Ctrl-C during the per-sample logging, say) writes
    nothing: Lightning resumes a state saved between validation batches as if that validation had
    run (its loop fast-forwards to the end of validation), so the epoch's metrics would never be
    logged (seen in tests/test_rerun.py: 13 epochs of 14 in the MLflow history). The last
    checkpoint stays, and the rerun trains that epoch again and validates it."""

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / LAST

    def on_exception(self, trainer, module, exception):
        if not isinstance(exception, KeyboardInterrupt | SystemExit) or trainer.validating:
            return
        partial = self.path.with_name(f".{LAST}.partial")
        trainer.save_checkpoint(partial)
        if trainer.is_global_zero:
            os.replace(partial, self.path)


def read_checkpoint(path: str | os.PathLike) -> dict:
    """A Lightning checkpoint read safely (``weights_only=True``)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        text = str(err)
        unsafe = re.search(r"Unsupported global: GLOBAL (\S+)", text)
        if unsafe:  # a pickle that would call code on loading: never loaded
            reason = (
                f"it holds a Python object ({unsafe.group(1)}) that only an unrestricted load would build"
            )
        else:
            reason = f"{type(err).__name__}: {text.strip().splitlines()[0] if text.strip() else 'no message'}"
        raise ValueError(f"{path} is not a readable clfnet checkpoint ({reason})") from None


def checkpoint_hparams(ckpt: dict, path, mode: str | None = None) -> dict:
    """A checkpoint's ClfLitModule hyperparameters, upgraded to today's (:mod:`clfnet.migrations`),
    refusing one of another mode than ``mode`` or of a head, pool or perception this clfnet lacks."""
    hparams = ckpt.get("hyper_parameters")
    if not isinstance(hparams, dict) or "mode" not in hparams:
        raise ValueError(f"{path} has no clfnet hyperparameters: not a ClfLitModule checkpoint")
    from clfnet.models.config import HEADS, POOLS
    from clfnet.models.encoder import PERCEPTIONS

    hparams = migrations.checkpoint_hparams(hparams)
    for key, known in (("head", HEADS), ("pool", POOLS), ("perception", PERCEPTIONS)):
        if hparams[key] not in known:
            raise ValueError(
                f"{path} is a checkpoint of {key} {hparams[key]!r}, which this clfnet does not know "
                f"({', '.join(known)}): evaluate it with the clfnet version that trained it"
            )
    if mode is not None and hparams["mode"] != mode:
        raise ValueError(f"{path} is a {hparams['mode']} checkpoint; a {mode} model was asked for")
    return hparams


def weights_sha256(state_dict: dict) -> str:
    """SHA-256 of a state dict's names, dtypes, shapes and values: the same weights, the same hash,
    wherever and however often they were saved."""
    import hashlib

    digest = hashlib.sha256()
    for name in sorted(state_dict):
        tensor = state_dict[name].detach().cpu().contiguous()
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)};".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def load_module(path: str | os.PathLike, mode: str | None = None):
    """The ``ClfLitModule`` of a checkpoint (upgraded by :mod:`clfnet.migrations`), refusing one of
    another mode than ``mode``. Its backbone is not initialised: the checkpoint's weights replace it."""
    from clfnet.lit.module import ClfLitModule

    ckpt = read_checkpoint(path)
    hparams = checkpoint_hparams(ckpt, path, mode)
    module = ClfLitModule(**{**hparams, "init": "none", "weights_path": None})
    module.load_state_dict(migrations.state_dict(ckpt["state_dict"]))
    return module
