"""Stereo versus monocular, for each head (``clfnet compare``, ``make compare``).

Each ``--config`` is one head's recipe (its ``model.head``: the thesis's or the grasp head);
every recipe trains in both modes on the same data with the same budget and seeds (only
``data.mode`` differs), is measured on the same validation split (unweighted metrics) and in the
same held-out closed-loop scenes, and the results go to a Markdown report and to an MLflow parent
run whose children are the training runs: mean +- std over seeds, training time, inference rate.

A variant is an ordinary training run of its config (the config's own experiment, ``trainer.seed``
and ``data.mode`` set): the stereo run of seed 0 is the run ``clfnet fit --config`` makes, so a
model ``make learn-cpu`` trained is reported, not trained again, and an interrupted compare resumes.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from clfnet.config import build, merge
from clfnet.tracking import PARENT_TAG, Tracking, resolve_tracking_uri

VAL_METRICS = ("val/mse_V", "val/mse_dV", "val/cosine", "val/descent_fraction")
LOOP_METRICS = (
    "reach_rate",
    "grasp_rate",
    "V_decrease_fraction",
    "shadow_cosine_mean",
    "shadow_target_error_median_m",
)
MODES = ("stereo", "mono")


def compare(
    config_paths: list[str],
    seeds: int,
    episodes: int,
    overrides: dict,
    episode_overrides: dict,
    out_dir: str | Path,
    tracking_uri: str | None = None,
    workers: int = 1,
) -> dict:
    from clfnet.control.controllers import LearnedController
    from clfnet.control.episode import EpisodeConfig
    from clfnet.control.evaluate import evaluate
    from clfnet.lit.config import load_config
    from clfnet.lit.run import fit

    if seeds < 1 or episodes < 1 or workers < 1:
        raise ValueError("--seeds, --episodes and --workers must be at least 1")
    episode = build(EpisodeConfig, episode_overrides, where="episode")
    bases = [load_config(path, overrides) for path in config_paths]  # a bad config fails before anything runs
    if len({str(Path(b.data.path).resolve()) for b in bases}) > 1:
        raise ValueError("the --config files train on different data.path: compare variants on the same data")
    base = bases[0]
    tracking = Tracking(resolve_tracking_uri(tracking_uri or base.run.tracking_uri, base.run.root))
    uri = tracking.uri
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for config_path, head_config in zip(config_paths, bases, strict=True):
        head = head_config.model.head
        for mode in MODES:
            for seed in range(seeds):
                variant = {"data": {"mode": mode}, "trainer": {"seed": seed, "progress_bar": False}}
                cfg = load_config(config_path, merge(overrides, variant))
                if resolve_tracking_uri(cfg.run.tracking_uri, cfg.run.root) != uri:
                    cfg.run.tracking_uri = uri  # the children go where their parent run goes
                start = time.perf_counter()
                result = fit(cfg)  # a rerun: the finished runs are reported, not retrained
                run = tracking.client.get_run(result.run_id)
                seconds = time.perf_counter() - start
                if result.already_finished:  # what training took when it ran
                    seconds = (run.info.end_time - run.info.start_time) / 1000
                row = {
                    "variant": f"{head}-{mode}",
                    "head": head,
                    "mode": mode,
                    "seed": seed,
                    "run_id": result.run_id,
                    "train_s": seconds,
                    **{k: run.data.metrics.get(k) for k in VAL_METRICS},
                }
                controller = LearnedController.load(result.best_checkpoint or result.last_checkpoint)
                summary = evaluate(
                    controller,
                    controller.dataset,
                    episodes=episodes,
                    out_dir=out / f"{head}-{mode}-seed{seed}",
                    config=episode,
                    record=1,
                    progress=False,
                    workers=workers,
                )
                row.update({k: summary.get(k) for k in LOOP_METRICS})
                row.update({f"unreached_{c}": n for c, n in summary["failure_classes"].items()})
                row["inference_hz"] = 1000 / summary["step_ms"]["inference"]
                row["loop_hz"] = summary["control_rate_hz"]
                rows.append(row)
    return write_report(rows, out, tracking, base.run.experiment, config_paths, episodes)


def _mean_std(values) -> str:
    v = np.array([x for x in values if x is not None], dtype=float)
    if len(v) == 0:
        return "-"
    return f"{v.mean():.4g} ± {v.std(ddof=1):.2g}" if len(v) > 1 else f"{v[0]:.4g}"


def write_report(rows, out: Path, tracking: Tracking, experiment: str, config_paths, episodes: int) -> dict:
    from clfnet.control.episode import FAILURE_CLASSES

    failures = [f"unreached_{c}" for c in FAILURE_CLASSES]  # why the unreached episodes failed, counted
    columns = [*VAL_METRICS, *LOOP_METRICS, *failures, "train_s", "inference_hz", "loop_hz"]
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    seeds = len({r["seed"] for r in rows})
    configs = ", ".join(f"`{p}`" for p in config_paths)
    lines = [
        f"# Stereo versus monocular per head: {configs}, {seeds} seed(s), {episodes} held-out episodes each",
        "",
        "| metric | " + " | ".join(variants) + " |",
        "|---|" + "---|" * len(variants),
    ]
    for col in columns:
        cells = [_mean_std(r[col] for r in rows if r["variant"] == v) for v in variants]
        lines.append(f"| {col} | " + " | ".join(cells) + " |")
    lines += ["", "Mean ± standard deviation over seeds; the runs:", ""]
    lines += [f"- {r['variant']} seed {r['seed']}: MLflow run {r['run_id']}" for r in rows]
    report = "\n".join(lines) + "\n"
    (out / "report.md").write_text(report)
    (out / "rows.json").write_text(json.dumps(rows, indent=2))
    metrics = {}
    for v in variants:
        for col in columns:
            values = [r[col] for r in rows if r["variant"] == v and r[col] is not None]
            if values:
                metrics[f"{v}/{col.replace('/', '_')}"] = float(np.mean(values))
    with tracking.run(experiment, "compare-" + "-".join(variants)) as pid:
        tracking.log(pid, metrics=metrics, params={"configs": ",".join(config_paths), "episodes": episodes})
        for r in rows:
            tracking.client.set_tag(r["run_id"], PARENT_TAG, pid)
        tracking.client.log_artifacts(pid, str(out))
    return {"report": report, "rows": rows, "mlflow_parent_run_id": pid, "path": str(out / "report.md")}
