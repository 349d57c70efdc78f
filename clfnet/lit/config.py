"""The training config: the typed sections of a ``clfnet fit`` YAML file and how it is read.

Below both the run (:mod:`clfnet.lit.run`, which trains) and the run folder
(:mod:`clfnet.lit.checkpoints`, which only knows where a config's checkpoints are): each imports
this module, never the other way round.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
from dataclasses import dataclass, field

from clfnet import migrations
from clfnet.config import build, flatten, load_recipe, merge
from clfnet.data.datamodule import DataConfig
from clfnet.models.config import ModelConfig
from clfnet.tracking import DEFAULT_ROOT


@dataclass
class LossConfig:
    alpha: float = 1.0
    beta: float = 6.0
    gamma: float = 0.5
    dtheta: float = 0.05  # rad: the Siamese rows' step in l_c (SPEC §7), whatever the dataset's stored one
    pose_weight: float = 1.0  # grasp head: weight of the direct pose term (position, rays, yaw, presence)
    yaw_clf_gradient: bool = False  # grasp head: let the V/dV loss's gradient reach the yaw code too


@dataclass
class OptimConfig:
    lr: float = 5e-4
    # plateau: ReduceLROnPlateau on val/loss (plateau_factor after plateau_patience epochs without
    # a better one); cosine: from lr down to 0 over the fit's max_epochs, every step.
    schedule: str = "plateau"
    plateau_factor: float = 0.5
    plateau_patience: int = 5


#: Lightning's precision names that clfnet trains with.
PRECISIONS = ("32-true", "bf16-mixed", "bf16-true", "16-mixed", "16-true", "64-true")


def cpu_bf16() -> str | None:
    """The CPU's bf16 matrix support (``amx_bf16`` or ``avx512_bf16``, from /proc/cpuinfo), or None:
    without it, bf16 autocast on the CPU emulates bf16 and runs slower than float32."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        return None
    return next((flag for flag in ("amx_bf16", "avx512_bf16") if flag in flags), None)


@dataclass
class TrainerConfig:
    max_epochs: int = 50
    accelerator: str = "auto"
    devices: int | str = 1
    strategy: str = "auto"
    num_nodes: int = 1
    precision: str | None = None  # auto or one of PRECISIONS; None: bf16-mixed on a GPU, 32-true on the CPU
    seed: int = 0
    channels_last: bool = True
    limit_train_batches: float | int | None = None
    limit_val_batches: float | int | None = None
    progress_bar: bool = True
    # None: the fit's last weights are its model. A decay in (0, 1): an exponential moving average
    # of the weights over about 1 / (1 - decay) steps (clfnet.lit.averaging), which validation,
    # the checkpoints and so the loop and the export use.
    ema_decay: float | None = None

    def uses_gpu(self) -> bool:
        import torch

        return torch.cuda.is_available() and self.accelerator in ("auto", "gpu", "cuda")

    def resolved_precision(self, gpu: bool, say: bool = False) -> str:
        """``precision``, checked, or its default; bf16 on a CPU without bf16 support is refused.
        ``auto``: bf16-mixed where the device has bf16 (a GPU, a CPU with AMX or AVX512-BF16),
        else 32-true, said on stderr when ``say``."""
        if self.precision is None:
            return "bf16-mixed" if gpu else "32-true"
        if self.precision == "auto":
            if gpu or cpu_bf16() is not None:
                return "bf16-mixed"
            if say:
                print(
                    "trainer.precision auto: this CPU has no bf16 support, training in 32-true",
                    file=sys.stderr,
                )
            return "32-true"
        if self.precision not in PRECISIONS:
            raise ValueError(
                f"trainer.precision must be auto or one of {', '.join(PRECISIONS)}, got {self.precision!r}"
            )
        if self.precision.startswith("bf16") and not gpu and cpu_bf16() is None:
            raise ValueError(
                f"trainer.precision {self.precision}: this CPU has no bf16 support (neither AMX nor "
                "AVX512-BF16 in /proc/cpuinfo), where bf16 runs slower than float32: use 32-true or auto"
            )
        return self.precision

    def checked_ema_decay(self) -> float | None:
        """``ema_decay``, refused unless None or strictly between 0 and 1."""
        if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
            raise ValueError(f"trainer.ema_decay must be between 0 and 1 (or null), got {self.ema_decay}")
        return self.ema_decay


@dataclass
class RunConfig:
    experiment: str = "clfnet"
    name: str | None = None  # default: <mode>-<hash of the config>
    root: str = DEFAULT_ROOT  # checkpoints and (for the embedded store) the MLflow database and artifacts
    tracking_uri: str | None = None  # default: $MLFLOW_TRACKING_URI, else sqlite:///<root>/mlflow.db
    top_k: int = 20  # worst validation samples recorded per epoch
    fresh: bool = False  # a new run (MLflow run and checkpoint folder) even if this config's exists
    run_id: str | None = None  # log into this existing MLflow run (a sweep's child run)
    register: bool = True  # a finished fit registers its last.ckpt as a model version (not a sweep's trials)
    pyfunc: bool = True  # the registered version carries the exported MLflow pyfunc model (about 20 s)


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
        # A run is what it trains: auto is hashed as the precision it resolves to on this machine.
        if d["trainer"]["precision"] == "auto":
            d["trainer"]["precision"] = self.trainer.resolved_precision(self.trainer.uses_gpu())
        # Keys added since runs were first named, at their old value, leave the hash as it was: a
        # run trained before them is found (and resumed, reported or evaluated) again.
        d = migrations.run_name_dict(d)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    def run_name(self, dataset_hash: str = "") -> str:
        """``run.name``, else ``<head>-<mode>-<hash of this config and of the dataset's config>``: a run
        resumes only with the same config on the same data (a regenerated dataset starts anew)."""
        digest = hashlib.sha256((self.fingerprint() + dataset_hash).encode()).hexdigest()
        return self.run.name or f"{self.model.head}-{self.data.mode}-{digest[:10]}"


def load_config(path: str | os.PathLike | None = None, overrides: dict | None = None) -> TrainConfig:
    """A TrainConfig from a YAML file (optional) with nested ``overrides`` applied on top."""
    data = load_recipe(path)[0] if path is not None else {}
    return build(TrainConfig, merge(data, overrides or {}))


def show_config(path: str | os.PathLike, overrides: dict | None = None) -> str:
    """The resolved config of a recipe as YAML, each value with where it came from: the recipe
    file that set it (its own or one of its ``base:`` chain), ``--set``, or the default."""
    import yaml

    data, sources = load_recipe(path)
    sources.update({key: "--set" for key in flatten(overrides or {})})
    config = build(TrainConfig, merge(data, overrides or {}))
    lines, current = [f"# {path}: the resolved config, each value with where it came from"], None
    for key, value in flatten(config.to_dict()).items():
        section, _, rest = key.partition(".")
        if rest and section != current:
            lines.append(f"{section}:")
        current = section
        shown = yaml.safe_dump(list(value) if isinstance(value, tuple) else value, default_flow_style=True)
        shown = shown.strip().removesuffix("...").strip()
        lines.append(f"{'  ' + rest if rest else section}: {shown}  # {sources.get(key, 'default')}")
    return "\n".join(lines)
