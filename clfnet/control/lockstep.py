"""Episodes in lockstep: one worker steps ``k`` episodes together and asks the controller about
all of them in one call per control step (a learned controller: one batched network call), the
physics and rendering of each episode unchanged (each in its own pybullet world).

Each episode is a generator (:func:`clfnet.control.episode.episode`) that yields its next
observation; the lanes of the controller (``Controller.lanes``) keep each episode's own state.
When an episode ends, its lane starts the next one, so the batch stays full until the indices
run out. A batch of ``k`` costs less per observation than ``k`` calls of one (``make
bench-inference``); its floating point differs from batch 1 in the last bits (about 1e-7
relative in float32), so a trajectory can differ from one-at-a-time's by that much.
"""

from __future__ import annotations

import time
from collections.abc import Iterator


def lockstep_rows(episodes, indices: Iterator[int], k: int) -> Iterator[dict]:
    """The rows of the episodes ``indices`` of ``episodes`` (a :class:`clfnet.control.pool.Episodes`),
    ``k`` stepped together, in the order they finish."""
    lanes = episodes.controller.lanes(k)
    answer = type(episodes.controller).answer
    running: dict[int, tuple] = {}  # lane -> (scene, episode generator, its pending observation)
    try:
        while True:
            for lane in range(k):
                while lane not in running and (index := next(indices, None)) is not None:
                    row = _start(episodes, index, lane, lanes[lane], running)
                    if row is not None:  # an episode that ended before its first step
                        yield row
            if not running:
                return
            order = sorted(running)
            t0 = time.perf_counter()
            answers = answer([lanes[lane] for lane in order], [running[lane][2] for lane in order])
            seconds = (time.perf_counter() - t0) / len(order)  # the batch's cost, shared
            for lane, (V, dV) in zip(order, answers, strict=True):
                scene, steps, _ = running[lane]
                try:
                    running[lane] = (scene, steps, steps.send((V, dV, seconds)))
                except StopIteration as done:
                    del running[lane]
                    scene.close()
                    yield episodes.row(done.value)
    finally:
        for scene, steps, _ in running.values():
            steps.close()
            scene.close()


def _start(episodes, index: int, lane: int, controller, running: dict) -> dict | None:
    """Episode ``index`` started in lane ``lane`` (its first observation in ``running``), or its
    row if it ended at once."""
    scene = episodes.world()
    try:
        steps = episodes.start(index, scene, controller)
        running[lane] = (scene, steps, next(steps))
    except StopIteration as done:
        scene.close()
        return episodes.row(done.value)
    except BaseException:
        scene.close()
        raise
    return None
