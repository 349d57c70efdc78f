"""Episodes side by side: ``workers`` processes, each with a copy of the controller and
``cpus / workers`` torch threads. Rendering (TinyRenderer) runs on one core, so on a small CPU
this is what keeps the cores busy. Each worker runs its episodes one at a time (``lockstep``
1, the reference) or ``lockstep`` of them together (:mod:`clfnet.control.lockstep`), taking the
next episode from a shared queue as one ends. Rows come back in the order the episodes finish."""

from __future__ import annotations

import multiprocessing
import os
import queue
import signal
import threading
import traceback
from pathlib import Path

from clfnet.control.episode import episode, run_episode
from clfnet.control.lockstep import lockstep_rows
from clfnet.control.perturb import NOMINAL
from clfnet.control.report import write_gif
from clfnet.control.scenes import draw_scenario
from clfnet.sim.scene import Scene


class Episodes:
    """The episodes of an evaluation: episode ``index`` run alone (``__call__``) or started as a
    generator for a lockstep worker (``start``), and its row (a GIF written if recorded)."""

    def __init__(self, controller, dataset, seed, scenes, config, out: Path, record: int, perturbation):
        self.controller, self.dataset, self.seed, self.scenes = controller, dataset, seed, scenes
        self.config, self.out, self.record = config, out, record
        self.perturbation = perturbation  # a clfnet.control.perturb.Perturbation (nominal: the config's lab)

    def world(self) -> Scene:
        """A fresh pybullet world for one episode: the perturbation's lab, if any."""
        return Scene(self.perturbation.world(self.dataset.sim))

    def __call__(self, index: int) -> dict:
        with self.world() as scene:
            scenario, disturbance = self._scenario(index, scene)
            result = run_episode(
                scene, scenario, self.controller, self.config, self.dataset, index < self.record, disturbance
            )
        return self.row(result)

    def start(self, index: int, scene: Scene, controller):
        """Episode ``index`` in ``scene`` (:meth:`world`) as a generator
        (:func:`clfnet.control.episode.episode`) for ``controller``, a lane of ``self.controller``."""
        scenario, disturbance = self._scenario(index, scene)
        return episode(
            scene, scenario, controller, self.config, self.dataset, index < self.record, disturbance
        )

    def _scenario(self, index: int, scene: Scene):
        p = self.perturbation
        scenario = draw_scenario(
            self.seed,
            index,
            self.scenes,
            scene,
            self.dataset,
            self.config,
            p.off_plane(self.dataset.off_plane),
        )
        return scenario, None if p.factor == NOMINAL else p.disturbance(self.seed, index)

    def row(self, result) -> dict:
        if result.frames:
            write_gif(self.out / f"episode_{result.index:03d}.gif", result, self.config.control_period)
        return result.summary()


_worker_episodes: Episodes | None = None


def _threads(workers: int) -> int:
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, cpus // workers)


def _start_worker(episodes: Episodes, threads: int) -> None:
    global _worker_episodes
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the parent, which ends the pool
    import torch

    torch.set_num_threads(threads)
    _worker_episodes = episodes


def _worker_episode(index: int) -> dict:
    return _worker_episodes(index)


def _lockstep_worker(episodes: Episodes, threads: int, k: int, todo, rows) -> None:
    """A worker's lockstep over the indices of the shared queue ``todo`` (None: no more); every
    row, or the traceback that ended it, goes to ``rows``."""
    _start_worker(episodes, threads)
    try:
        for row in lockstep_rows(episodes, iter(todo.get, None), k):
            rows.put(row)
    except BaseException:  # the parent raises it: a worker's error must not pass silently
        rows.put(traceback.format_exc())


def rows_as_they_finish(episodes: Episodes, todo: list[int], workers: int, lockstep: int = 1):
    """The rows of the episodes ``todo``, as they finish."""
    workers = min(workers, len(todo))
    if workers <= 1:
        yield from lockstep_rows(episodes, iter(todo), lockstep) if lockstep > 1 else map(episodes, todo)
        return
    # A `kill` of this process alone (SIGTERM, a scheduler's) stops its workers too, as Ctrl-C
    # does: by default it would end this process at once and leave them driving the rest of the
    # episodes, orphaned, for nobody (seen: two workers for 10 minutes after their parent).
    main = threading.current_thread() is threading.main_thread()  # only there can it be set
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler) if main else None
    try:
        yield from _pooled_rows(episodes, todo, workers, lockstep)
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous)


def _pooled_rows(episodes: Episodes, todo: list[int], workers: int, lockstep: int):
    ctx = multiprocessing.get_context("spawn")  # as the generator's and the sweep's workers
    if lockstep == 1:
        with ctx.Pool(workers, _start_worker, (episodes, _threads(workers))) as pool:
            yield from pool.imap_unordered(_worker_episode, todo)
        return
    indices, rows = ctx.Queue(), ctx.Queue()
    for index in [*todo, *[None] * workers]:
        indices.put(index)
    args = (episodes, _threads(workers), lockstep, indices, rows)
    processes = [ctx.Process(target=_lockstep_worker, args=args, daemon=True) for _ in range(workers)]
    for process in processes:
        process.start()
    try:
        for _ in todo:
            row = _next_row(rows, processes)
            if isinstance(row, str):
                raise RuntimeError(f"a lockstep worker failed:\n{row}")
            yield row
    finally:
        for process in processes:
            process.terminate()
            process.join()


def _next_row(rows, processes):
    """The next row a worker put; an error if every worker died without one."""
    while True:
        try:
            return rows.get(timeout=1.0)
        except queue.Empty:
            if not any(process.is_alive() for process in processes) and rows.empty():
                raise RuntimeError("the lockstep workers ended before every episode was driven") from None
