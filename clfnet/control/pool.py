"""Episodes side by side: ``workers`` processes, each with a copy of the controller and
``cpus / workers`` torch threads. Rendering (TinyRenderer) runs on one core, so on a small CPU
this is what keeps the cores busy. Rows come back in the order the episodes finish."""

from __future__ import annotations

import multiprocessing
import os
import signal
from pathlib import Path

from clfnet.control.episode import run_episode
from clfnet.control.report import write_gif
from clfnet.control.scenes import draw_scenario
from clfnet.sim.scene import Scene


class Episodes:
    """Runs episode ``index`` of an evaluation and returns its row (a GIF written if recorded)."""

    def __init__(self, controller, dataset, seed, scenes, config, out: Path, record: int):
        self.controller, self.dataset, self.seed, self.scenes = controller, dataset, seed, scenes
        self.config, self.out, self.record = config, out, record

    def __call__(self, index: int) -> dict:
        with Scene(self.dataset.sim) as scene:
            scenario = draw_scenario(self.seed, index, self.scenes, scene, self.dataset, self.config)
            result = run_episode(
                scene, scenario, self.controller, self.config, self.dataset, record=index < self.record
            )
        if result.frames:
            write_gif(self.out / f"episode_{index:03d}.gif", result, self.config.control_period)
        return result.summary()


_worker_episodes: Episodes | None = None


def _start_worker(episodes: Episodes, threads: int) -> None:
    global _worker_episodes
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the parent, which ends the pool
    import torch

    torch.set_num_threads(threads)
    _worker_episodes = episodes


def _worker_episode(index: int) -> dict:
    return _worker_episodes(index)


def rows_as_they_finish(episodes: Episodes, todo: list[int], workers: int):
    """The rows of the episodes ``todo``, as they finish."""
    if workers == 1 or len(todo) <= 1:
        yield from map(episodes, todo)
        return
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    workers = min(workers, len(todo))
    ctx = multiprocessing.get_context("spawn")  # as the generator's and the sweep's workers
    with ctx.Pool(workers, _start_worker, (episodes, max(1, cpus // workers))) as pool:
        yield from pool.imap_unordered(_worker_episode, todo)
