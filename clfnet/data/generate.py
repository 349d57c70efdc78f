"""Generate a dataset into a zarr store with several processes, resumably.

Work is cut into blocks of ``block_size`` consecutive samples. A block belongs to one process
at a time, which draws, renders and labels its samples and writes them as one slice; the
``done`` flags are written last, so a sample is either complete or not marked done. Blocks are
split between processes (and between ``--shard K/M`` jobs on several machines) by index, so
processes never write the same file.

Interruption (Ctrl-C, SIGTERM): each process finishes its current sample, writes the finished
part of its block and stops; the next run of the same command generates only what is missing.
A process killed outright loses the unwritten part of its current block, nothing else. Since
every sample is a pure function of (seed, index), the final store is the same array for array
whatever the interruptions, the process count and the shard split.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from clfnet.data import store as store_mod
from clfnet.data.config import DatasetConfig
from clfnet.data.randomize import Randomizer
from clfnet.data.sampling import check_reachable, draw_sample
from clfnet.kinematics import siamese_descriptors
from clfnet.locks import exclusive
from clfnet.lyapunov import cube_clf


@dataclass
class Timing:
    """Seconds spent per stage (for ``make bench-data``)."""

    sample: float = 0.0  # cube layout, tool pose, IK and collision checks
    render: float = 0.0
    visibility: float = 0.0  # each cube's visible fraction from the segmentation masks
    labels: float = 0.0  # the exact cLf and its gradient (per block, batched)
    write: float = 0.0
    samples: int = 0
    busy: float = 0.0  # wall time from a process's first sample to its last write (max over processes)
    lost: list[str] = field(default_factory=list)  # chunk files of finished blocks found lost, made again
    error: str | None = None  # why a worker could not write

    def add(self, other: Timing) -> None:
        for k in ("sample", "render", "visibility", "labels", "write", "samples"):
            setattr(self, k, getattr(self, k) + getattr(other, k))
        self.busy = max(self.busy, other.busy)
        self.error = self.error or other.error


class BlockBuffer:
    """The finished samples of one block, in index order, in preallocated arrays until written."""

    def __init__(self, start: int, capacity: int):
        self.start, self.capacity, self.count = start, capacity, 0
        self.arrays: dict[str, np.ndarray] = {}

    def add(self, **values) -> None:
        for k, v in values.items():
            v = np.asarray(v)
            if k not in self.arrays:
                self.arrays[k] = np.empty((self.capacity, *v.shape), dtype=v.dtype)
            self.arrays[k][self.count] = v
        self.count += 1

    def __len__(self) -> int:
        return self.count


def parse_shard(text: str | None) -> tuple[int, int]:
    if text is None:
        return 0, 1
    try:
        k, m = (int(v) for v in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard must look like K/M (for example 0/4), got {text!r}") from None
    if not (m >= 1 and 0 <= k < m):
        raise ValueError(f"--shard {text}: need 0 <= K < M")
    return k, m


def labels(
    joints: np.ndarray, cubes: np.ndarray, present: np.ndarray, config: DatasetConfig
) -> dict[str, np.ndarray]:
    """Exact labels (SPEC §3) for a block of samples, batched, float64."""
    joints, cubes, present = torch.from_numpy(joints), torch.from_numpy(cubes), torch.from_numpy(present)
    res = cube_clf(joints, cubes, present, **config.clf_scales)
    return {
        "clf": res.V.numpy(),
        "clf_grad": res.dV.numpy(),
        "clf_per_target": res.V_j.numpy(),
        "target": res.target.numpy().astype(np.int8),
        "margin": res.margin.numpy(),
        "descriptors": siamese_descriptors(joints, config.dtheta).float().numpy(),
    }


def write_block(group, buffer: BlockBuffer, config: DatasetConfig, timing: Timing) -> None:
    if not len(buffer):
        return
    t0 = time.perf_counter()
    data = {k: v[: len(buffer)] for k, v in buffer.arrays.items()}
    data.update(labels(data["joints"], data["cubes"], data["present"], config))
    t1 = time.perf_counter()
    sl = slice(buffer.start, buffer.start + len(buffer))
    with store_mod.writing():
        for name in store_mod.arrays_in(group):
            if name != "done":
                group[name][sl] = data[name]
        group["done"][sl] = True  # last: a sample marked done is complete
    timing.labels += t1 - t0
    timing.write += time.perf_counter() - t1


class _Stop:
    """Set by SIGINT/SIGTERM in a worker: finish the sample, write the block, exit."""

    requested = False

    @classmethod
    def install(cls) -> None:
        def handler(signum, frame):
            cls.requested = True

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)


def make_sample(
    index: int, scene, config: DatasetConfig, randomizer: Randomizer | None, timing: Timing
) -> dict:
    """Sample ``index``: drawn (in its randomised lab, with ``randomizer``), rendered and its
    visibility measured, as the arrays of one row of the store (the labels come per block)."""
    t0 = time.perf_counter()
    table_top_z, draws = None, None
    if randomizer is not None:
        draws = config.randomize.draw(config.seed, index, config.sim.render.light_direction)
        table_top_z = randomizer.table_top(scene, draws)
    off_plane = config.off_plane if config.off_plane.on else None
    draw = draw_sample(config.seed, index, scene, config.sampling, table_top_z, off_plane)
    if randomizer is not None:
        randomizer.stage(scene, draws, draw.cubes, draw.present, index, table_top_z)
    t1 = time.perf_counter()
    (left, seg_left), (right, seg_right) = scene.render("left"), scene.render("right")
    t2 = time.perf_counter()
    visibility = scene.visibility({"left": seg_left, "right": seg_right}, draw.cubes, draw.present)
    images = {"left": left, "right": right}
    extra = {} if off_plane is None else {"blocks": draw.blocks}
    if randomizer is not None:
        images, extra = randomizer.images(images, draws, index), {**extra, "randomization": draws}
    timing.sample += t1 - t0
    timing.render += t2 - t1
    timing.visibility += time.perf_counter() - t2
    timing.samples += 1
    return dict(
        **images,
        joints=draw.joints,
        cubes=draw.cubes,
        present=draw.present,
        visibility=visibility,
        anchor=np.int8(draw.anchor),
        attempts=np.int32(draw.attempts),
        rejected_ik=np.int32(draw.rejected_ik),
        rejected_collision=np.int32(draw.rejected_collision),
        **extra,
    )


def generate_blocks(path: str, blocks: list[int], config: DatasetConfig, progress=None, scene=None) -> Timing:
    """Fill ``blocks`` of the store at ``path`` (skipping samples already done). Returns timings."""
    from clfnet.sim.scene import Scene

    group = store_mod.open_store(path, mode="r+", expect=config)
    done = group["done"]
    own_scene = scene is None
    scene = scene or Scene(config.sim)
    randomizer = Randomizer(config.randomize, config.seed) if config.randomize.on else None
    timing = Timing()
    began = time.perf_counter()
    try:
        for b in blocks:
            start, stop = b * config.block, min((b + 1) * config.block, config.samples)
            flags = done[start:stop]
            if flags.all():
                continue
            # Samples are written in index order, so what is missing is a suffix of the block.
            first = start + int(np.argmin(flags))
            buffer = BlockBuffer(first, stop - first)
            for index in range(first, stop):
                if _Stop.requested:
                    break
                buffer.add(**make_sample(index, scene, config, randomizer, timing))
                if progress is not None:
                    with progress.get_lock():
                        progress.value += 1
            write_block(group, buffer, config, timing)
            if _Stop.requested:
                break
    finally:
        timing.busy = time.perf_counter() - began
        if own_scene:
            scene.close()
    return timing


#: Exit code of a worker that stopped early on a signal (as a shell reports SIGINT).
STOPPED = 130


#: Exit code of a worker that could not write (a full disk, a lost mount); it says why in its Timing.
WRITE_FAILED = 3


def _worker(path, blocks, config_dict, progress, timings):
    _Stop.install()
    torch.set_num_threads(1)
    config = DatasetConfig.from_dict(config_dict)
    try:
        timing = generate_blocks(path, blocks, config, progress)
    except OSError as err:  # what was written stays; the samples of the unwritten part are not done
        timings.put(Timing(error=f"{err.strerror or err} ({err.filename or path})"))
        raise SystemExit(WRITE_FAILED) from None
    timings.put(timing)
    if _Stop.requested:
        raise SystemExit(STOPPED)


def prepare(path: str | os.PathLike, config: DatasetConfig):
    """Open the store at ``path`` for ``config`` (resuming) or create it. Bad input raises ValueError."""
    config.check()
    check_reachable(config.sim.scene, config.sampling, config.off_plane.highest(config.sim.scene.cube_size))
    path = Path(path)
    if path.exists():
        return store_mod.open_store(path, mode="r+", expect=config)
    if not path.parent.exists():
        raise store_mod.StoreError(f"cannot create {path}: the folder {path.parent} does not exist")
    return store_mod.create(path, config)


def generate(
    path: str | os.PathLike,
    config: DatasetConfig,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    show_progress=True,
) -> Timing:
    """Generate (or resume) the dataset at ``path``. Raises KeyboardInterrupt after a clean stop."""
    if workers < 1:
        raise ValueError(f"--workers must be at least 1, got {workers}")
    group = prepare(path, config)
    k, m = shard
    # Two commands filling the same shard would write the same files: the second is refused.
    lock = Path(path).with_name(
        f".{Path(path).name}.lock-shard-{k}-of-{m}"
    )  # beside it: zarr lists what is inside
    with exclusive(lock, f"shard {k}/{m} of {path}"):
        return _generate(path, group, config, workers, shard, show_progress)


def _watch(procs: list, progress, bar, already: int) -> bool:
    """Start the worker processes and show their progress until they end; whether this process
    was interrupted (Ctrl-C, or SIGTERM: ``kill`` stops cleanly too), which stops them."""
    interrupted = False
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        for p in procs:
            p.start()
        while any(p.is_alive() for p in procs):
            time.sleep(0.2)
            if bar is not None:
                bar.n = already + progress.value
                bar.refresh()
    except KeyboardInterrupt:
        interrupted = True
        for p in procs:  # they got SIGINT from the terminal too; SIGTERM covers a kill of us alone
            if p.is_alive():
                os.kill(p.pid, signal.SIGTERM)
        for p in procs:
            p.join()
    finally:
        signal.signal(signal.SIGTERM, previous)
        if bar is not None:
            bar.n = already + progress.value
            bar.close()
    return interrupted


def _generate(
    path, group, config: DatasetConfig, workers: int, shard: tuple[int, int], show_progress
) -> Timing:
    k, m = shard
    lost = store_mod.verify(group, path, blocks=range(k, config.blocks, m))
    store_mod.mark_unfinished(group, {d.block for d in lost})
    done = group["done"][:]
    ours = (np.arange(config.samples) // config.block) % m == k  # samples of this shard's blocks
    todo = [
        b for b in range(k, config.blocks, m) if not done[b * config.block : (b + 1) * config.block].all()
    ]
    mine, already = int(ours.sum()), int((done & ours).sum())
    timing = Timing(lost=[str(d) for d in lost])
    if not todo:
        return timing
    ctx = mp.get_context("spawn")
    progress, timings = ctx.Value("q", 0), ctx.Queue()
    procs = [
        ctx.Process(target=_worker, args=(str(path), todo[w::workers], config.to_dict(), progress, timings))
        for w in range(min(workers, len(todo)))
    ]
    bar = None
    if show_progress:
        from tqdm import tqdm

        bar = tqdm(
            total=mine, initial=already, unit="sample", desc=f"generate {Path(path).name}", smoothing=0.1
        )
    interrupted = _watch(procs, progress, bar, already)
    while not timings.empty():
        timing.add(timings.get())
    for p in procs:
        p.join()
    stopped = [p.exitcode == STOPPED for p in procs]
    failed = [p.exitcode for p in procs if p.exitcode not in (0, STOPPED, None)]
    if interrupted or any(stopped):  # a worker may see the signal before this process does
        raise KeyboardInterrupt
    if timing.error:
        raise RuntimeError(
            f"could not write {path}: {timing.error}; the finished samples are kept, rerun the same "
            "command to resume once there is room"
        )
    if failed:
        raise RuntimeError(
            f"{len(failed)} generator process(es) failed (exit codes {failed}); rerun to resume"
        )
    return timing
