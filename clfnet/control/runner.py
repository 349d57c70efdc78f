"""An evaluation: controllers driven over a list of closed-loop episodes, as an object with named
settings whose ``run(controller)`` returns what it measured (:class:`EvaluationResult`).

Every episode runs in a fresh pybullet world (reset state in pybullet is not bit-exact), so a
seed gives the same scenes and, for the oracle, the same results. Episodes are appended to
``episodes.jsonl`` as they finish: an interrupted evaluation resumes where it stopped, and a
finished one is read back, not driven again. ``workers`` processes run episodes side by side
(:mod:`clfnet.control.pool`); the log then holds the episodes in the order they finished, each
row with its ``index``; the result holds them in index order. Each worker steps ``lockstep``
episodes together, one batched network call per step for all of them (:mod:`clfnet.control.lockstep`);
``lockstep=1`` runs them one at a time, the reference the lockstep's outcomes are measured against.

Outputs in the evaluation's folder: ``episodes.jsonl``, ``summary.json``, ``V_t.png`` and the
GIFs of the first ``record`` episodes (:mod:`clfnet.control.report`). Its MLflow run is
:func:`clfnet.control.tracking.log_to_mlflow`.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from clfnet import migrations
from clfnet.config import build
from clfnet.control.episode import EpisodeConfig
from clfnet.control.perturb import Perturbation
from clfnet.control.pool import Episodes, rows_as_they_finish
from clfnet.control.protocol import Controller
from clfnet.control.report import plot_V
from clfnet.control.scenes import SCENE_KINDS, draw_scenario
from clfnet.control.stats import classify, summarise
from clfnet.data.config import DatasetConfig
from clfnet.data.sampling import check_reachable
from clfnet.locks import exclusive
from clfnet.sim.scene import Scene

LOG = "episodes.jsonl"


@dataclass
class EvaluationResult:
    """``summary``: what ``summary.json`` holds; ``rows``: every episode's row, in index order."""

    summary: dict
    rows: list[dict]
    out_dir: Path


@dataclass
class Evaluation:
    """``episodes`` episodes in the ``scenes`` (``heldout`` or ``train`` layouts) of ``seed`` and
    the scene of ``dataset``; the first ``record`` recorded as GIFs; ``workers`` processes, each
    stepping ``lockstep`` episodes together."""

    dataset: DatasetConfig
    episodes: int
    out_dir: str | Path
    seed: int = 0
    scenes: str = "heldout"
    config: EpisodeConfig = field(default_factory=EpisodeConfig)
    record: int = 3
    progress: bool = True
    workers: int = 1
    lockstep: int = 1
    perturbation: Perturbation = field(default_factory=Perturbation)  # the lab unlike its config

    def check(self) -> None:
        """Every setting, and that the scenes can be drawn: refused before anything is written."""
        self.config.check()
        self.perturbation.check()
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise ValueError(f"episodes must be a positive integer, got {self.episodes!r}")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"workers must be a positive integer, got {self.workers!r}")
        if not isinstance(self.lockstep, int) or self.lockstep < 1:
            raise ValueError(f"lockstep must be a positive integer, got {self.lockstep!r}")
        if self.scenes not in SCENE_KINDS:
            raise ValueError(f"scenes must be one of {SCENE_KINDS}, got {self.scenes!r}")
        self.dataset.check()
        cam = self.dataset.sim.camera
        if cam.width % self.config.render_scale or cam.height % self.config.render_scale:
            raise ValueError(
                f"render_scale {self.config.render_scale} does not divide the {cam.width}x{cam.height} cameras"
            )
        off_plane = self.perturbation.off_plane(self.dataset.off_plane)
        off_plane.check()
        scene_config = self.dataset.sim.scene
        check_reachable(scene_config, self.dataset.sampling, off_plane.highest(scene_config.cube_size))
        with Scene(
            self.perturbation.world(self.dataset.sim)
        ) as scene:  # a layout that cannot be drawn fails now
            draw_scenario(self.seed, 0, self.scenes, scene, self.dataset, self.config, off_plane)

    def header(self, controller: Controller) -> dict:
        """The log's first line: what the episodes are of (a rerun with other settings is refused)."""
        return {
            "controller": controller.name,
            "checkpoint": str(controller.checkpoint or ""),
            "weights_sha256": controller.weights_sha256,  # the path alone can be rewritten
            "scenes": self.scenes,
            "seed": self.seed,
            "dataset_config_hash": self.dataset.fingerprint(),
            "episode": dataclasses.asdict(self.config),
            # only where there is one: the logs of nominal evaluations stay as they were
            **(
                {} if self.perturbation.factor == "nominal" else {"perturbation": self.perturbation.to_dict()}
            ),
        }

    def run(self, controller: Controller) -> EvaluationResult:
        """Drive the episodes not yet in the log, then summarise all of them."""
        self.check()
        out = Path(self.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        header = self.header(controller)
        # Two evaluations appending to one log would interleave their episodes: the second is refused.
        with exclusive(out.with_name(f".{out.name}.lock"), f"the evaluation in {out}"):
            rows = read_log(out / LOG, json.loads(json.dumps(header)))
            if not rows:
                (out / LOG).write_text(json.dumps(header) + "\n")
            self._drive(controller, out, rows)
        rows = sorted((row for row in rows if row["index"] < self.episodes), key=lambda row: row["index"])
        # How the episodes were run: not part of what they are (outcomes equal; floats to ~1e-7).
        how = {"lockstep": self.lockstep, "runtime": controller.runtime}
        summary = {**header, **how, **summarise(rows, self.config)}
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        plot_V(out / "V_t.png", rows, self.config.control_period, f"{controller.name}, {self.scenes} scenes")
        return EvaluationResult(summary, rows, out)

    def _drive(self, controller: Controller, out: Path, rows: list[dict]) -> None:
        """The missing episodes, each appended to the log (and to ``rows``) as it finishes."""
        from tqdm import tqdm

        done = {row["index"] for row in rows}
        todo = [index for index in range(self.episodes) if index not in done]
        bar = tqdm(
            total=self.episodes,
            initial=self.episodes - len(todo),
            desc=f"evaluate {controller.name}",
            unit="episode",
            disable=not self.progress,
        )
        episodes = Episodes(
            controller, self.dataset, self.seed, self.scenes, self.config, out, self.record, self.perturbation
        )
        with (out / LOG).open("a") as f:
            for row in rows_as_they_finish(episodes, todo, self.workers, self.lockstep):
                f.write(json.dumps(row) + "\n")
                f.flush()
                rows.append(row)
                bar.update(1)
                bar.set_postfix(
                    reached=sum(r["reached"] for r in rows), grasped=sum(r["grasped"] for r in rows)
                )
        bar.close()


def episode_rows(out_dir: str | Path) -> list[dict]:
    """The episode rows of an evaluation folder's log (after its header), in index order: for a
    folder evaluated before (a report of it), not for the result of a run, which holds them."""
    header, *lines = (Path(out_dir) / LOG).read_text().splitlines()
    rows = upgraded([json.loads(line) for line in lines], json.loads(header))
    return sorted(rows, key=lambda r: r["index"])


def read_log(path: Path, header: dict) -> list[dict]:
    """The episodes an earlier run of this evaluation finished. A line cut by an interruption is
    cut off the file (that episode runs again), so the next row starts on a line of its own."""
    if not path.is_file():
        return []
    data = path.read_bytes()
    lines, end = [], 0
    for line in data.splitlines(keepends=True):
        try:
            lines.append(json.loads(line) if line.endswith(b"\n") else None)
        except json.JSONDecodeError:
            lines.append(None)
        if lines[-1] is None:
            lines.pop()
            break
        end += len(line)
    if not lines:
        return []  # not even the header was written whole: start again
    stored = migrations.episodes_header(lines[0])
    if stored != header:
        if {**stored, "weights_sha256": None} == {**header, "weights_sha256": None}:
            raise ValueError(
                f"{path} holds episodes of other weights of {header['checkpoint']} (rewritten since, by a "
                "resumed training?): give another --out or delete the folder"
            )
        raise ValueError(
            f"{path} holds an evaluation with other settings; give another --out or delete the folder"
        )
    if end < len(data):
        with path.open("r+b") as f:
            f.truncate(end)
    return upgraded(lines[1:], stored)


def upgraded(rows: list[dict], header: dict) -> list[dict]:
    """Rows of a log as today's (:func:`clfnet.migrations.episode_row`), judged by the episode
    settings of the log's ``header``."""
    failure_of = classify(build(EpisodeConfig, header["episode"], "episode"))
    return [migrations.episode_row(row, failure_of) for row in rows]
