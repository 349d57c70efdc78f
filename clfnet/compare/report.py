"""A compare's results: ``report.md`` (the metrics per variant, the paired table, the view bins and
the answer), ``rows.json``, ``paired.csv``, ``compare.png``, and the MLflow parent run of its
training and evaluation runs, with the paired table as an MLflow table."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from clfnet.compare.stats import OUTCOMES, paired_variants
from clfnet.tracking import PARENT_TAG, Tracking, log_table

VAL_METRICS = ("val/mse_V", "val/mse_dV", "val/cosine", "val/descent_fraction", "val/position_error_m")
LOOP_METRICS = (
    "reach_rate",
    "grasp_rate",
    "V_decrease_fraction",
    "shadow_cosine_mean",
    "shadow_target_error_median_m",
)
PAIRED_TABLE = "paired_episodes.json"


def paired_table(rows: list[dict], episodes_of: dict, scenes) -> list[dict]:
    """One row per scene x training seed x variant: how the episode ended, and its scene's start
    as the cameras saw it (``scenes``: ``clfnet.viewbins.scene_views``, with its bins; or None)."""
    table = []
    for r in rows:
        for e in episodes_of[r["variant"], r["seed"]]:
            row = {
                "scene": e["index"],
                "scene_seed": r["scene_seed"],
                "seed": r["seed"],
                "variant": r["variant"],
                **{
                    k: e.get(k)
                    for k in ("reached", "grasped", "outcome", "failure", "position_error", "angle_error_deg")
                },
            }
            if scenes is not None and e["index"] in scenes.index:
                row.update({k: v for k, v in scenes.loc[e["index"]].items()})
            table.append(row)
    return table


def _pts(x) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100 * x:.0f}"


def answer(found: dict) -> str:
    """The one-sentence answer: what the paired difference in reach found, or what it could not."""
    d, (a, b) = found["reached"], found["labels"]
    if d["low"] > 0 or d["high"] < 0:
        return (
            f"{a} {'helps' if d['difference'] > 0 else 'hurts'} reach against {b} by {100 * abs(d['difference']):.0f} "
            f"points ({100 * d['low']:+.0f} to {100 * d['high']:+.0f}, 95% interval; exact McNemar p = {d['p']:.2g})."
        )
    if not math.isfinite(d["detectable"]):
        return f"{a} against {b}: no scene told them apart in reach ({d['pairs']} scene x seed pairs, none discordant)."
    return (
        f"{a} against {b}: no difference in reach larger than {_pts(d['detectable'])} points could be found at this "
        f"budget ({d['pairs']} scene x seed pairs; measured {100 * d['difference']:+.1f}, "
        f"{100 * d['low']:+.1f} to {100 * d['high']:+.1f})."
    )


def paired_markdown(found: dict) -> list[str]:
    """The paired section of the report: per outcome, the rates, the difference with its interval
    and McNemar's p, what the budget could detect; and the answer."""
    if not found:
        return []
    a, b = found["labels"]
    lines = [
        f"## {a} minus {b}, scene by scene",
        "",
        f"| outcome | {a} | {b} | {a} - {b} (95% CI) | discordant ({a} / {b}), exact McNemar p | smallest detectable |",
        "|---|---|---|---|---|---|",
    ]
    for key in OUTCOMES:
        d = found[key]
        lines.append(
            f"| {key} | {_pts(d['a'])}% ± {_pts(d['a_sd'])} | {_pts(d['b'])}% ± {_pts(d['b_sd'])} | "
            f"{100 * d['difference']:+.1f} ({100 * d['low']:+.1f} to {100 * d['high']:+.1f}) | "
            f"{d['only_a']} / {d['only_b']}, p = {d['p']:.3g} | {_pts(d['detectable'])} points |"
        )
    return [
        *lines,
        "",
        "Rates: mean ± standard deviation over training seeds, in points. Interval: bootstrap over scenes "
        "(BCa) of each scene's difference averaged over seeds. Smallest detectable: at 80% power, two-sided "
        "5%, for the discordance seen.",
        "",
        answer(found),
        "",
    ]


def where_markdown(views: dict | None) -> list[str]:
    if not views:
        return []
    names = views["names"]
    a, b = names if len(names) == 2 else (names[0], "-")
    lines = [
        "## Where a second view should help",
        "",
        "Validation: every present cube of every validation sample, its position error averaged over the "
        "seeds (bins: `clfnet/viewbins.py`; the worse view's seen fraction, one view occluded, distance "
        "from the rig).",
        "",
        f"| bins | bin | cubes | {a} error (mm) | {b} error (mm) | {a} - {b} (mm, 95% CI) |",
        "|---|---|---|---|---|---|",
    ]
    for v in views["validation"]:
        mm = [f"{1000 * v[n]:.1f}" for n in names]
        diff = (
            f"{1000 * v['difference']:+.1f} ({1000 * v['low']:+.1f} to {1000 * v['high']:+.1f})"
            if math.isfinite(v["difference"])
            else "-"
        )
        lines.append(f"| {v['bins']} | {v['bin']} | {v['cubes']} | {' | '.join(mm)} | {diff} |")
    if views["loop"]:
        lines += [
            "",
            "In the loop: each held-out scene by its start (the cube the true cLf is smallest for, as the "
            "cameras see it before the arm moves); reach pooled over seeds.",
            "",
            f"| bins | bin | scenes | {a} reach | {b} reach | {a} - {b} (points, 95% CI) | discordant, p |",
            "|---|---|---|---|---|---|---|",
        ]
        for d in views["loop"]:
            lines.append(
                f"| {d['bins']} | {d['bin']} | {d['scenes']} | {_pts(d['a'])}% | {_pts(d['b'])}% | "
                f"{100 * d['difference']:+.0f} ({100 * d['low']:+.0f} to {100 * d['high']:+.0f}) | "
                f"{d['only_a']} / {d['only_b']}, p = {d['p']:.2g} |"
            )
    return [*lines, ""]


def plot(found: dict, rows: list[dict], path: Path) -> None:
    """Reach and grasp per variant (each seed a dot, the mean with its 95% bootstrap interval) and
    the paired difference with its interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(found["names"])
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.6), gridspec_kw={"width_ratios": [3, 2]})
    for i, key in enumerate(OUTCOMES):
        d = found[key]
        rate = {"reached": "reach_rate", "grasped": "grasp_rate"}[key]
        for j, (name, mean, sd) in enumerate(
            zip(names, (d["a"], d["b"]), (d["a_sd"], d["b_sd"]), strict=True)
        ):
            x = i * 3 + j
            seeds = [100 * r[rate] for r in rows if r["variant"] == name]
            left.scatter([x] * len(seeds), seeds, color=f"C{j}", alpha=0.5, s=14)
            left.errorbar(
                x,
                100 * mean,
                yerr=0 if not math.isfinite(sd) else 100 * sd,
                fmt="s",
                color=f"C{j}",
                capsize=4,
                label=name if i == 0 else None,
            )
    left.set_xticks([0.5, 3.5], list(OUTCOMES))
    left.set_ylabel("% of held-out scenes")
    left.set_title("mean ± sd over seeds (dots: each seed)", fontsize=9)
    left.set_ylim(0, 105)
    left.legend(loc="lower right", fontsize=8)
    for i, key in enumerate(OUTCOMES):
        d = found[key]
        right.errorbar(
            100 * d["difference"],
            i,
            xerr=[[100 * (d["difference"] - d["low"])], [100 * (d["high"] - d["difference"])]],
            fmt="o",
            color="k",
            capsize=4,
        )
        if math.isfinite(d["detectable"]):
            right.axvspan(
                -100 * d["detectable"],
                100 * d["detectable"],
                ymin=i / 2 + 0.1,
                ymax=i / 2 + 0.4,
                color="0.85",
                zorder=0,
            )
    right.axvline(0, color="0.5", lw=0.8)
    right.set_yticks([0, 1], list(OUTCOMES))
    right.set_ylim(-0.5, 1.5)
    right.set_xlabel(f"{names[0]} - {names[1]} (points)")
    right.set_title("paired difference, 95% CI (grey: not detectable)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _mean_std(values) -> str:
    v = np.array([x for x in values if x is not None], dtype=float)
    if len(v) == 0:
        return "-"
    return f"{v.mean():.4g} ± {v.std(ddof=1):.2g}" if len(v) > 1 else f"{v[0]:.4g}"


def _columns() -> list[str]:
    """The per-variant metrics of the report: validation, closed loop, why the unreached failed, timing."""
    from clfnet.control.failures import FAILURE_CLASSES

    failures = [f"unreached_{c}" for c in FAILURE_CLASSES]  # why the unreached episodes failed, counted
    return [*VAL_METRICS, *LOOP_METRICS, *failures, "train_s", "inference_hz", "loop_hz"]


def report_markdown(rows, found, views, config_paths, axis, episodes: int) -> str:
    """``report.md``: the metrics per variant (mean ± sd over seeds), the paired table, the view
    bins and the runs."""
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    seeds = len({r["seed"] for r in rows})
    configs = ", ".join(f"`{p}`" for p in config_paths)
    lines = [
        f"# {' against '.join(variants)} ({configs}, varying {', '.join(axis)}): {seeds} seed(s), "
        f"{episodes} held-out episodes each",
        "",
        "| metric | " + " | ".join(variants) + " |",
        "|---|" + "---|" * len(variants),
    ]
    for col in _columns():
        cells = [_mean_std(r.get(col) for r in rows if r["variant"] == v) for v in variants]
        lines.append(f"| {col} | " + " | ".join(cells) + " |")
    lines += ["", "Mean ± standard deviation over seeds.", ""]
    lines += paired_markdown(found)
    lines += where_markdown(views)
    lines += ["The runs:", ""]
    lines += [
        f"- {r['variant']} seed {r['seed']}: training run {r['run_id']}"
        + (f", evaluation run {r['evaluation_run_id']}" if r.get("evaluation_run_id") else "")
        for r in rows
    ]
    return "\n".join(lines) + "\n"


def parent_metrics(rows, found) -> dict[str, float]:
    """The parent run's metrics: each variant's mean of every column, and the paired statistics."""
    metrics = {}
    for v in dict.fromkeys(r["variant"] for r in rows):
        for col in _columns():
            values = [r[col] for r in rows if r["variant"] == v and r.get(col) is not None]
            if values:
                metrics[f"{v}/{col.replace('/', '_')}"] = float(np.mean(values))
    for key in OUTCOMES if found else ():
        for stat in ("difference", "low", "high", "p", "detectable"):
            metrics[f"paired/{key}_{stat}"] = found[key][stat]
    return metrics


def log_parent_run(tracking: Tracking, experiment: str, rows, found, table, out: Path, params: dict) -> str:
    """The MLflow parent run of the training and evaluation runs (each tagged with it): the mean
    metrics, the answer, the paired table and the files."""
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    with tracking.run(experiment, "compare-" + "-".join(variants)) as pid:
        tracking.log(pid, metrics=parent_metrics(rows, found), params=params)
        if found:
            tracking.client.set_tag(pid, "clfnet.answer", answer(found))
        for r in rows:
            for child in (r["run_id"], r.get("evaluation_run_id")):
                if child:
                    tracking.client.set_tag(child, PARENT_TAG, pid)
        if len(table):
            log_table(tracking.client, pid, table, PAIRED_TABLE)
        for name in ("report.md", "rows.json", "paired.csv", "compare.png"):
            if (out / name).is_file():
                tracking.client.log_artifact(pid, str(out / name))
    return pid


def write_report(
    rows,
    episodes_of,
    views,
    out: Path,
    tracking: Tracking,
    experiment: str,
    config_paths,
    axis,
    episodes: int,
) -> dict:
    """``report.md``, ``rows.json``, ``paired.csv``, ``compare.png``; the MLflow parent run of the
    training and evaluation runs, with the mean metrics, the paired table and the files."""
    import pandas as pd

    found = paired_variants(rows, episodes_of)
    report = report_markdown(rows, found, views, config_paths, axis, episodes)
    (out / "report.md").write_text(report)
    (out / "rows.json").write_text(json.dumps(rows, indent=2))
    table = pd.DataFrame(paired_table(rows, episodes_of, views["scenes"] if views else None))
    table.to_csv(out / "paired.csv", index=False)
    if found:
        plot(found, rows, out / "compare.png")
    params = {
        "configs": ",".join(config_paths),
        "episodes": episodes,
        "seeds": len({r["seed"] for r in rows}),
        "axis": ",".join(axis),
    }
    pid = log_parent_run(tracking, experiment, rows, found, table, out, params)
    return {
        "report": report,
        "rows": rows,
        "paired": found,
        "answer": answer(found) if found else None,
        "views": views,
        "mlflow_parent_run_id": pid,
        "path": str(out / "report.md"),
    }
