"""Evaluate controllers over a list of closed-loop episodes: success rates, errors, Lyapunov check, timing.

Every episode runs in a fresh pybullet world (reset state in pybullet is not bit-exact), so a
seed gives the same scenes and, for the oracle, the same results. Episodes are appended to
``episodes.jsonl`` as they finish: an interrupted evaluation resumes where it stopped.

``workers`` processes run episodes side by side, each with a copy of the controller and
``cpus / workers`` torch threads. Rendering (TinyRenderer) runs on one core, so on a small CPU
this is what keeps the cores busy. The log then holds the episodes in the order they finished,
each row with its ``index``; the summary reads them in index order.

Outputs in the evaluation's folder: ``episodes.jsonl``, ``summary.json``, ``V_t.png`` (true V
against time for every episode) and ``episode_NNN.gif`` (left camera, V(t) beside it) for the
first few episodes. The summary and the files go to MLflow as a run of their own, tagged with
the training run (and model version) of the checkpoint, with its scene set as a dataset input and
``episodes_table.json``, a table with a row per episode.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import multiprocessing
import os
import signal
from pathlib import Path

import numpy as np

from clfnet import migrations
from clfnet.control.episode import (
    FAILURE_CLASSES,
    EpisodeConfig,
    EpisodeResult,
    draw_scenario,
    failure_class,
    run_episode,
)
from clfnet.data.config import DatasetConfig
from clfnet.data.sampling import check_reachable
from clfnet.locks import exclusive
from clfnet.sim.scene import Scene

EVALUATE_EXPERIMENT = "clfnet-evaluate"
EPISODES_TABLE = "episodes_table.json"  # the evaluation run's MLflow table, a row per episode


def wilson(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarise(rows: list[dict], config: EpisodeConfig) -> dict:
    """The metrics of issue 5 from per-episode rows (``EpisodeResult.summary()``)."""
    n = len(rows)
    reached = [r for r in rows if r["reached"]]
    grasped = sum(r["grasped"] for r in rows)
    steps = sum(r["steps"] for r in rows)
    timing = {k: sum(r["timing"][k] for r in rows) for k in ("render", "inference", "physics")}
    stops: dict[str, int] = {}
    for r in rows:
        stops[r["outcome"]] = stops.get(r["outcome"], 0) + 1
    failures = {k: v for k, v in stops.items() if k not in ("reached", "converged")}
    per_step_ms = {k: 1000 * v / max(steps, 1) for k, v in timing.items()}
    loop_s = sum(timing.values()) / max(steps, 1)
    return {
        "episodes": n,
        "reach_rate": len(reached) / n if n else math.nan,
        "reach_ci95": wilson(len(reached), n),
        "grasp_rate": grasped / n if n else math.nan,
        "grasp_ci95": wilson(grasped, n),
        # of the reached episodes, the fraction grasped (a grasp also follows a convergence or a time-out)
        "grasp_given_reach": sum(r["grasped"] for r in reached) / len(reached) if reached else math.nan,
        "time_to_reach_median_s": float(np.median([r["time_to_reach"] for r in reached]))
        if reached
        else None,
        "time_to_reach_mean_s": float(np.mean([r["time_to_reach"] for r in reached])) if reached else None,
        "final_position_error_median_m": float(np.median([r["position_error"] for r in rows])),
        "final_angle_error_median_deg": float(np.median([r["angle_error_deg"] for r in rows])),
        "reached_smallest_V_cube": (
            sum(r["reached_cube"] == r["smallest_V_cube"] for r in reached) / len(reached)
            if reached
            else None
        ),
        "failures": failures,
        "stops": stops,
        **_failure_summary(rows, config),
        "grasp_attempts": sum(r.get("grasp_attempted", r["reached"]) for r in rows),
        **_shadow_summary(rows),
        "control_steps": steps,
        "V_decrease_fraction": sum(r["decreasing_steps"] for r in rows) / max(steps, 1),
        "V_decrease_fraction_reached": (
            sum(r["decreasing_steps"] for r in reached) / max(sum(r["steps"] for r in reached), 1)
            if reached
            else None
        ),
        "step_ms": per_step_ms,
        "control_rate_hz": 1 / loop_s if loop_s > 0 else None,
        "control_rate_without_physics_hz": (
            1000 / (per_step_ms["render"] + per_step_ms["inference"])
            if per_step_ms["render"] + per_step_ms["inference"] > 0
            else None
        ),
    }


def _failure_summary(rows: list[dict], config: EpisodeConfig) -> dict:
    """Why the episodes that did not reach failed (``failure_class``): the counts, and per
    episode the class, how the reach ended and how far off the tool and the model's last
    estimate of its target cube were."""
    unreached = []
    for r in rows:
        if r["reached"]:
            continue
        errors_m, errors_deg = (
            r.get("shadow_target_error_m") or [None],
            r.get("shadow_target_error_deg") or [None],
        )
        final_m, final_deg = errors_m[-1], errors_deg[-1]
        unreached.append(
            {
                "index": r["index"],
                # an episode logged before the field existed is classified from its row
                "failure": r.get("failure") or failure_class(r["outcome"], final_m, final_deg, config),
                "outcome": r["outcome"],
                "position_error_m": r["position_error"],
                "angle_error_deg": r["angle_error_deg"],
                "final_estimate_error_m": final_m,
                "final_estimate_error_deg": final_deg,
            }
        )
    counts = {c: sum(u["failure"] == c for u in unreached) for c in FAILURE_CLASSES}
    return {"failure_classes": counts, "unreached": unreached}


def _shadow_summary(rows: list[dict]) -> dict:
    """Means over every control step of every episode of the learned model's shadow metrics."""
    cosine = [c for r in rows for c in r.get("shadow_cosine", [])]
    if not cosine:
        return {}
    descent = [d for r in rows for d in r["shadow_descent"]]
    out = {"shadow_cosine_mean": float(np.mean(cosine)), "shadow_descent_fraction": float(np.mean(descent))}
    error_m = np.array([e for r in rows for e in r["shadow_target_error_m"]], dtype=float)
    if len(error_m):
        error_deg = np.array([e for r in rows for e in r["shadow_target_error_deg"]], dtype=float)
        real = np.isfinite(error_m)
        out["shadow_phantom_target_fraction"] = float(1 - real.mean())  # heading for an absent cube
        if real.any():
            out["shadow_target_error_median_m"] = float(np.median(error_m[real]))
            out["shadow_target_error_p90_m"] = float(np.percentile(error_m[real], 90))
            out["shadow_target_error_median_deg"] = float(np.median(error_deg[real]))
        final = [r["shadow_target_error_m"][-1] for r in rows if r["shadow_target_error_m"]]
        final = np.array(final, dtype=float)
        if np.isfinite(final).any():
            out["shadow_final_target_error_median_m"] = float(np.median(final[np.isfinite(final)]))
    return out


#: Rows of the side-by-side table of ``clfnet evaluate``: (label, summary key, format).
EVALUATE_ROWS = (
    ("episodes", "episodes", "{}"),
    ("reach", "reach_rate", "{:.1%}"),
    ("reach 95% CI", "reach_ci95", "{0[0]:.1%}-{0[1]:.1%}"),
    ("grasp", "grasp_rate", "{:.1%}"),
    ("grasp 95% CI", "grasp_ci95", "{0[0]:.1%}-{0[1]:.1%}"),
    ("time to reach, median (s)", "time_to_reach_median_s", "{:.2f}"),
    ("final position error, median (m)", "final_position_error_median_m", "{:.3f}"),
    ("final angle error, median (deg)", "final_angle_error_median_deg", "{:.1f}"),
    ("reached the smallest-V cube", "reached_smallest_V_cube", "{:.1%}"),
    ("steps where the true V fell", "V_decrease_fraction", "{:.2%}"),
    ("how the reach phase ended", "stops", "{}"),
    (
        "why not reached: approach / wrong cube / estimate / stopped short",
        "failure_classes",
        "{0[approach]} / {0[wrong_cube]} / {0[estimate]} / {0[stopped_short]}",
    ),
    ("grasps attempted", "grasp_attempts", "{}"),
    ("shadow: cos(predicted dV, true dV), mean", "shadow_cosine_mean", "{:.3f}"),
    ("shadow: steps the prediction descends", "shadow_descent_fraction", "{:.1%}"),
    ("shadow: target cube error, median (m)", "shadow_target_error_median_m", "{:.3f}"),
    ("shadow: target cube error, median (deg)", "shadow_target_error_median_deg", "{:.1f}"),
    ("shadow: final target cube error, median (m)", "shadow_final_target_error_median_m", "{:.3f}"),
    (
        "render / inference / physics (ms/step)",
        "step_ms",
        "{0[render]:.1f} / {0[inference]:.1f} / {0[physics]:.1f}",
    ),
    ("control rate without physics (Hz)", "control_rate_without_physics_hz", "{:.0f}"),
)


def episode_rows(out_dir: str | Path) -> list[dict]:
    """The episode rows of an evaluation's ``episodes.jsonl`` (after its header), in index order."""
    lines = (Path(out_dir) / "episodes.jsonl").read_text().splitlines()[1:]
    return sorted((json.loads(line) for line in lines), key=lambda r: r["index"])


def mcnemar_p(only_a: int, only_b: int) -> float:
    """The exact McNemar test's two-sided p-value on the discordant pairs: a binomial test of
    ``only_a`` against ``only_b`` (1 where no pair disagrees)."""
    from scipy.stats import binomtest

    return float(binomtest(only_a, only_a + only_b).pvalue) if only_a + only_b else 1.0


def paired(a: list[dict], b: list[dict], key: str) -> dict:
    """Two controllers on the same scenes, episode by episode: how often ``key`` (reached,
    grasped) held for both, for one only, for neither, and the exact McNemar test's two-sided
    p-value on the discordant pairs (a binomial test of ``only_a`` against ``only_b``)."""
    if [r["index"] for r in a] != [r["index"] for r in b]:
        raise ValueError("paired evaluations must hold the same episodes")
    x, y = np.array([r[key] for r in a], bool), np.array([r[key] for r in b], bool)
    only_a, only_b = int((x & ~y).sum()), int((~x & y).sum())
    p = mcnemar_p(only_a, only_b)
    return {
        "both": int((x & y).sum()),
        "only_a": only_a,
        "only_b": only_b,
        "neither": int((~x & ~y).sum()),
        "p": p,
    }


def paired_lines(names: list[str], rows: list[list[dict]]) -> list[str]:
    """One line per pair of evaluations on the same scenes (their ``episode_rows``) and per
    outcome: the paired counts."""
    lines = []
    for i in range(len(rows)):
        for j in range(i + 1, len(rows)):
            for key in ("reached", "grasped"):
                c = paired(rows[i], rows[j], key)
                lines.append(
                    f"paired, {key}: {names[i]} only {c['only_a']}, {names[j]} only {c['only_b']}, both "
                    f"{c['both']}, neither {c['neither']} (exact McNemar p = {c['p']:.3g})"
                )
    return lines


def evaluate_table(summaries: list[dict]) -> str:
    def cell(fmt, value):
        return "-" if value is None else fmt.format(value)

    rows = [["", *[s["controller"] for s in summaries]]]
    rows += [[label, *[cell(fmt, s.get(key)) for s in summaries]] for label, key, fmt in EVALUATE_ROWS]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows)


def _gif(path: Path, result: EpisodeResult, period: float) -> None:
    """The left camera with V(t) drawn beside it, one frame per control step (then the grasp)."""
    from PIL import Image, ImageDraw

    frames = result.frames
    if not frames:
        return
    h, w, _ = frames[0].shape
    V = np.maximum(np.asarray(result.V, dtype=float), 1e-4)
    logs = np.log10(V)
    lo, hi = min(logs.min(), -2.0), max(logs.max(), 0.5)
    pw, pad = max(w, 160), 12
    xs = pad + (pw - 2 * pad) * np.arange(len(V)) / max(len(V) - 1, 1)
    ys = pad + (h - 2 * pad) * (hi - logs) / (hi - lo)
    images = []
    for k, frame in enumerate(frames):
        canvas = Image.new("RGB", (w + pw, h), "white")
        canvas.paste(Image.fromarray(frame), (0, 0))
        draw = ImageDraw.Draw(canvas)
        draw.line([(w + pad, pad), (w + pad, h - pad), (w + pw - pad, h - pad)], fill="grey")
        draw.line([(w + x, y) for x, y in zip(xs, ys, strict=True)], fill="steelblue", width=2)
        j = min(k, len(V) - 1)
        draw.ellipse([w + xs[j] - 3, ys[j] - 3, w + xs[j] + 3, ys[j] + 3], fill="red")
        phase = "reach" if k < len(V) - 1 else ("grasp" if result.grasp_attempted else result.outcome)
        draw.text(
            (w + pad + 4, 2), f"t={min(k, len(V) - 1) * period:.2f}s V={V[j]:.3f} {phase}", fill="black"
        )
        images.append(canvas)
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 * period), loop=0)


def _plot_V(path: Path, rows: list[dict], period: float, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    colours = {"reached": "tab:green", "converged": "tab:blue", "timeout": "tab:orange"}
    for r in rows:
        t = np.arange(len(r["V"])) * period
        ax.plot(t, np.maximum(r["V"], 1e-5), lw=0.8, alpha=0.6, color=colours.get(r["outcome"], "tab:red"))
    ax.set_yscale("log")
    ax.set_xlabel("time (s, simulated)")
    ax.set_ylabel("true V")
    ax.set_title(f"{title}: green reached, blue converged, orange timed out, red failed", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _read_done(path: Path, header: dict) -> list[dict]:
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
    return lines[1:]


class _Episodes:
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
            _gif(self.out / f"episode_{index:03d}.gif", result, self.config.control_period)
        return result.summary()


_worker_episodes: _Episodes | None = None


def _start_worker(episodes: _Episodes, threads: int) -> None:
    global _worker_episodes
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the parent, which ends the pool
    import torch

    torch.set_num_threads(threads)
    _worker_episodes = episodes


def _worker_episode(index: int) -> dict:
    return _worker_episodes(index)


def _rows(episodes: _Episodes, todo: list[int], workers: int):
    """The rows of the episodes ``todo``, as they finish."""
    if workers == 1 or len(todo) <= 1:
        yield from map(episodes, todo)
        return
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    workers = min(workers, len(todo))
    ctx = multiprocessing.get_context("spawn")  # as the generator's and the sweep's workers
    with ctx.Pool(workers, _start_worker, (episodes, max(1, cpus // workers))) as pool:
        yield from pool.imap_unordered(_worker_episode, todo)


def evaluate(
    controller,
    dataset: DatasetConfig,
    *,
    episodes: int,
    out_dir: str | Path,
    seed: int = 0,
    scenes: str = "heldout",
    config: EpisodeConfig | None = None,
    record: int = 3,
    progress: bool = True,
    workers: int = 1,
) -> dict:
    """Run ``episodes`` episodes of ``controller`` in the scenes of ``dataset`` (``scenes``: the
    ``heldout`` or the ``train`` layouts of ``seed``); the first ``record`` are recorded as GIFs;
    ``workers`` processes run them side by side. Returns the summary (also written to
    ``out_dir/summary.json``)."""
    config = config or EpisodeConfig()
    config.check()
    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    dataset.check()
    check_reachable(dataset.sim.scene, dataset.sampling)
    with Scene(dataset.sim) as scene:
        draw_scenario(seed, 0, scenes, scene, dataset, config)  # a layout that cannot be drawn fails now
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    header = {
        "controller": controller.name,
        "checkpoint": str(getattr(controller, "checkpoint", "")),
        "weights_sha256": getattr(controller, "weights_sha256", None),  # the path alone can be rewritten
        "scenes": scenes,
        "seed": seed,
        "dataset_config_hash": dataset.fingerprint(),
        "episode": dataclasses.asdict(config),
    }
    # Two evaluations appending to one log would interleave their episodes: the second is refused.
    with exclusive(out.with_name(f".{out.name}.lock"), f"the evaluation in {out}"):
        log = out / "episodes.jsonl"
        rows = _read_done(log, json.loads(json.dumps(header)))
        if not rows:
            log.write_text(json.dumps(header) + "\n")
        from tqdm import tqdm

        done = {row["index"] for row in rows}
        todo = [index for index in range(episodes) if index not in done]
        bar = tqdm(
            total=episodes,
            initial=episodes - len(todo),
            desc=f"evaluate {controller.name}",
            unit="episode",
            disable=not progress,
        )
        run = _Episodes(controller, dataset, seed, scenes, config, out, record)
        with log.open("a") as f:
            for row in _rows(run, todo, workers):
                f.write(json.dumps(row) + "\n")
                f.flush()
                rows.append(row)
                bar.update(1)
                bar.set_postfix(
                    reached=sum(r["reached"] for r in rows), grasped=sum(r["grasped"] for r in rows)
                )
        bar.close()
    rows = sorted((row for row in rows if row["index"] < episodes), key=lambda row: row["index"])
    summary = {**header, **summarise(rows, config)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    _plot_V(out / "V_t.png", rows, config.control_period, f"{controller.name}, {scenes} scenes")
    return summary


def _finite(value):
    return value if value is None or not isinstance(value, float) or math.isfinite(value) else None


def episode_table(rows: list[dict], summary: dict, out_dir: str | Path) -> dict[str, list]:
    """One row per episode, as columns, for the evaluation run's MLflow table: the scene, how it
    ended and why, the errors, the time to reach, the model's shadow figures and the GIF."""
    out = Path(out_dir)

    def last(r, key):
        return _finite((r.get(key) or [None])[-1])

    def mean(r, key):
        values = r.get(key) or []
        return float(np.mean(values)) if values else None

    return {
        "index": [r["index"] for r in rows],
        "seed": [summary["seed"]] * len(rows),
        "scenes": [summary["scenes"]] * len(rows),
        "outcome": [r["outcome"] for r in rows],
        "failure": [r.get("failure") for r in rows],
        "reached": [r["reached"] for r in rows],
        "grasped": [r["grasped"] for r in rows],
        "position_error_m": [r["position_error"] for r in rows],
        "angle_error_deg": [r["angle_error_deg"] for r in rows],
        "time_to_reach_s": [r["time_to_reach"] for r in rows],
        "steps": [r["steps"] for r in rows],
        "final_V": [_finite(r["V"][-1]) if r["V"] else None for r in rows],
        "shadow_cosine_mean": [mean(r, "shadow_cosine") for r in rows],
        "shadow_descent_fraction": [mean(r, "shadow_descent") for r in rows],
        "final_estimate_error_m": [last(r, "shadow_target_error_m") for r in rows],
        "final_estimate_error_deg": [last(r, "shadow_target_error_deg") for r in rows],
        "gif": [
            f"episode_{r['index']:03d}.gif" if (out / f"episode_{r['index']:03d}.gif").is_file() else None
            for r in rows
        ],
    }


def log_to_mlflow(
    summary: dict,
    out_dir: str | Path,
    uri: str,
    training_run_id: str | None,
    rows: list[dict],
    model_version: str | None = None,
) -> tuple[str, bool]:
    """One MLflow run for one evaluation: its metrics and files, its scene set as a dataset input,
    a table with a row per episode (``episodes_table.json``), tagged with (and so linked to) the
    training run and the model version. The run's id, and whether it was logged now: an
    evaluation already logged whole (the same folder and summary) is not logged again."""
    from clfnet.lineage import log_inputs, scenes_dataset
    from clfnet.tracking import Tracking, flatten, log_table

    tracking = Tracking(uri)
    key = hashlib.sha256(
        (str(Path(out_dir).resolve()) + json.dumps(summary, sort_keys=True)).encode()
    ).hexdigest()[:16]
    found = tracking.client.search_runs(
        [tracking.experiment(EVALUATE_EXPERIMENT)],
        f"tags.`clfnet.evaluation` = '{key}' and attributes.status = 'FINISHED'",
        max_results=1,
    )
    if found:
        return found[0].info.run_id, False
    tags = {"clfnet.evaluation": key}
    if training_run_id:
        tags["clfnet.training_run_id"] = training_run_id
    if model_version:
        tags["clfnet.model_version"] = model_version
    flat = flatten(summary)
    params = {k: v for k, v in flat.items() if isinstance(v, str) or k.startswith("episode.")}
    params.update(episodes=summary["episodes"], seed=summary["seed"])
    metrics = {
        k: v
        for k, v in flat.items()
        if isinstance(v, int | float) and not isinstance(v, bool) and k not in params
    }
    for rate in ("reach", "grasp"):
        metrics[f"{rate}_ci95_low"], metrics[f"{rate}_ci95_high"] = summary[f"{rate}_ci95"]
    scenes = scenes_dataset(summary)
    name = f"evaluate-{summary['controller']}-{summary['scenes']}"
    with tracking.run(EVALUATE_EXPERIMENT, name, tags=tags) as run_id:
        tracking.log(run_id, metrics=metrics, params=params)
        log_inputs(tracking.client, run_id, [(scenes, "evaluation")])
        log_table(tracking.client, run_id, episode_table(rows, summary, out_dir), EPISODES_TABLE)
        tracking.client.log_artifacts(run_id, str(out_dir))
    return run_id, True
