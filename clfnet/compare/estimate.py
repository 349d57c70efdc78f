"""How long a compare's remaining work will take, timed before it starts: a few training batches
and control steps of each variant, scaled by the epochs and episodes still to do (a sweep's
estimate, ``clfnet.sweep.workers.sweep_estimate``, times its trials with the same clocks)."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np


def seconds_per_batch(cfg, batches: int = 3):
    """Training seconds per batch of ``cfg`` on its own data and model, and the model: a throwaway
    fit of ``batches`` + 1 batches (the first is the warm-up), nothing logged or saved."""
    import tempfile

    import lightning.pytorch as pl
    import torch

    from clfnet.data.datamodule import ClfDataModule
    from clfnet.lit.run import build_module

    class Clock(pl.Callback):
        def __init__(self):
            self.seconds, self.start = [], 0.0

        def on_train_batch_start(self, *args):
            self.start = time.perf_counter()

        def on_train_batch_end(self, *args):
            self.seconds.append(time.perf_counter() - self.start)

    datamodule = ClfDataModule(cfg.data)
    datamodule.setup()
    module = build_module(cfg, datamodule)
    # The same steps without the plateau schedule, which waits for a validation this fit skips.
    module.configure_optimizers = lambda: torch.optim.Adam(module.parameters(), lr=cfg.optim.lr)
    clock = Clock()
    with tempfile.TemporaryDirectory() as tmp:
        pl.Trainer(
            max_steps=batches + 1,
            limit_val_batches=0,
            accelerator=cfg.trainer.accelerator,
            precision=cfg.trainer.resolved_precision(cfg.trainer.uses_gpu()),
            logger=False,
            enable_checkpointing=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            callbacks=[clock],
            default_root_dir=tmp,
        ).fit(module, datamodule)
    return float(np.median(clock.seconds[1:])), datamodule


def seconds_per_epoch(cfg) -> float:
    """Seconds of one training epoch of ``cfg`` (its train batches, as limited, and its validation),
    from :func:`seconds_per_batch`."""
    batch, datamodule = seconds_per_batch(cfg)
    train_batches = math.ceil(len(datamodule.train_indices) / cfg.data.batch_size)
    if cfg.trainer.limit_train_batches is not None:
        train_batches = min(train_batches, int(cfg.trainer.limit_train_batches))
    val_batches = math.ceil(len(datamodule.val_indices) / cfg.data.batch_size)
    # A validation batch is a forward pass: about a third of a training step.
    return batch * (train_batches + val_batches / 3)


def seconds_per_episode(cfg, dataset, episode, workers: int) -> float:
    """At most what one closed-loop episode of ``cfg``'s model costs with ``workers`` side by
    side: every control step to the time limit, each a render of the views and one inference."""
    import torch

    from clfnet.data.datamodule import ClfDataModule
    from clfnet.lit.run import build_module
    from clfnet.sim.scene import Scene, views_of

    datamodule = ClfDataModule(cfg.data)
    datamodule.setup()
    module = build_module(cfg, datamodule).eval()
    views = len(views_of(cfg.data.mode))
    size = cfg.data.augment_config.size
    images, joints = torch.rand(1, views, 3, size, size), torch.zeros(1, 6)
    with torch.no_grad(), Scene(dataset.sim) as scene:
        module(images, joints)  # warm-up
        start = time.perf_counter()
        for _ in range(3):
            module(images, joints)
            for name in ("left", "right")[:views]:
                scene.render(name)
        step = (time.perf_counter() - start) / 3
    return step * episode.time_limit / episode.control_period / workers


def _duration(seconds: float) -> str:
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{max(minutes, 1)} min"


def estimate(jobs, episodes: int, episode, dataset, out: Path, workers: int) -> str:
    """How long the trainings and episodes still to do will take, from the configs' epoch counts
    and step rates timed now (``seconds_per_batch``, ``seconds_per_episode``); finished trainings
    and logged episodes cost nothing. ``jobs``: ``(variant, seed, cfg)``."""
    from clfnet.data import store as store_mod
    from clfnet.lit.checkpoints import choose_run_dir, read_record

    total, parts, measured = 0.0, [], {}  # measured: variant name -> (epoch s, episode s)
    trainings = driven = 0
    for variant, seed, cfg in jobs:
        log = out / f"{variant.name}-seed{seed}" / "episodes.jsonl"
        done = max(0, len(log.read_text().splitlines()) - 1) if log.is_file() else 0
        todo_episodes = max(0, episodes - done)
        digest = store_mod.open_store(cfg.data.path).attrs["config_hash"]
        record = read_record(choose_run_dir(cfg, digest))
        finished = record.get("finished") and cfg.trainer.max_epochs <= record["finished"]["max_epochs"]
        if finished and not todo_episodes:
            continue
        epoch, per_episode = measured.get(variant.name, (None, None))
        if not finished:
            if epoch is None:
                epoch = seconds_per_epoch(cfg)
            total += epoch * cfg.trainer.max_epochs
            trainings += 1
        if per_episode is None:
            per_episode = seconds_per_episode(cfg, dataset, episode, workers)
        measured[variant.name] = (epoch, per_episode)
        total += per_episode * todo_episodes
        driven += todo_episodes
    for name, (epoch, per_episode) in measured.items():
        epoch = "" if epoch is None else f"an epoch {_duration(epoch)}, "
        parts.append(f"{name}: {epoch}an episode at most {per_episode:.1f} s")
    if not (trainings or driven):
        return "compare: every training and episode is done: reporting"
    return (
        f"compare: {trainings} training(s) and {driven} episode(s) to run, about {_duration(total)} at most"
        f" ({'; '.join(parts)})"
    )
