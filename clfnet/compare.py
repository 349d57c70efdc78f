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
import math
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


def detectable_difference(pairs: int, discordant: float, alpha: float = 0.05, power: float = 0.8) -> float:
    """The smallest difference of two rates that the two-sided McNemar test on ``pairs`` paired
    outcomes detects with ``power`` at level ``alpha``, when a fraction ``discordant`` of the pairs
    disagree (Connor's normal approximation, n = (z_a sqrt(psi) + z_b sqrt(psi - d^2))^2 / d^2,
    solved for d with scipy); NaN where no pair disagreed or too few pairs for any."""
    from scipy import optimize, stats

    z_a, z_b = stats.norm.ppf(1 - alpha / 2), stats.norm.ppf(power)
    psi = discordant
    if psi <= 0 or pairs <= z_a**2:
        return math.nan

    def gap(d):
        return pairs * d**2 - (z_a * math.sqrt(psi) + z_b * math.sqrt(max(psi - d**2, 0.0))) ** 2

    return float(optimize.brentq(gap, 1e-9, math.sqrt(psi)))


def paired_difference(a, b, confidence: float = 0.95, power: float = 0.8, seed: int = 0) -> dict:
    """Two variants' outcomes (True where the episode reached, say) in the same scenes with the same
    training seeds, as ``(seeds, scenes)`` arrays: each one's rate and its spread over seeds; the
    paired difference a - b with a bootstrap interval over scenes (``scipy.stats.bootstrap``,
    BCa, of each scene's difference averaged over the seeds); the exact McNemar test on the
    discordant scene x seed pairs (:func:`~clfnet.control.evaluate.mcnemar_p`); and the smallest difference this
    many pairs could detect at the discordance seen (:func:`detectable_difference`)."""
    from scipy import stats

    from clfnet.control.evaluate import mcnemar_p

    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.ndim != 2 or a.shape != b.shape:
        raise ValueError(
            f"paired outcomes must be two (seeds, scenes) arrays of one shape, got {a.shape}, {b.shape}"
        )
    per_scene = (a.astype(float) - b.astype(float)).mean(axis=0)
    difference = float(per_scene.mean())
    if np.ptp(per_scene) == 0:  # every scene differs alike (by 0, say): nothing to resample
        low = high = difference
    else:
        found = stats.bootstrap(
            (per_scene,), np.mean, confidence_level=confidence, method="BCa", rng=np.random.default_rng(seed)
        )
        low, high = float(found.confidence_interval.low), float(found.confidence_interval.high)
    only_a, only_b = int((a & ~b).sum()), int((~a & b).sum())
    p = mcnemar_p(only_a, only_b)
    rates_a, rates_b = a.mean(axis=1), b.mean(axis=1)
    return {
        "a": float(rates_a.mean()),
        "a_sd": float(rates_a.std(ddof=1)) if len(rates_a) > 1 else math.nan,
        "b": float(rates_b.mean()),
        "b_sd": float(rates_b.std(ddof=1)) if len(rates_b) > 1 else math.nan,
        "difference": difference,
        "low": low,
        "high": high,
        "only_a": only_a,
        "only_b": only_b,
        "pairs": int(a.size),
        "p": p,
        "detectable": detectable_difference(a.size, (only_a + only_b) / a.size, 1 - confidence, power),
    }


def paired_modes(rows: list[dict], out: Path) -> dict:
    """Per head with both modes: stereo against mono, episode by episode, for reach and grasp
    (:func:`paired_difference` over the seeds both modes trained and the scenes both drove)."""
    from clfnet.control.evaluate import episode_rows

    found = {}
    for head in dict.fromkeys(r["head"] for r in rows):
        seeds = sorted({r["seed"] for r in rows if r["head"] == head})
        trained = {(r["mode"], r["seed"]) for r in rows if r["head"] == head}
        if not all((mode, seed) in trained for mode in MODES for seed in seeds):
            continue  # a mode (or a seed of one) is missing: nothing to pair
        episodes = {
            mode: [episode_rows(out / f"{head}-{mode}-seed{seed}") for seed in seeds] for mode in MODES
        }
        for stereo, mono in zip(*episodes.values(), strict=True):
            if [e["index"] for e in stereo] != [e["index"] for e in mono]:
                raise ValueError(
                    f"{head}: the modes' evaluations hold different episodes: they cannot be paired"
                )
        found[head] = {
            key: paired_difference(
                [[e[key] for e in seed] for seed in episodes["stereo"]],
                [[e[key] for e in seed] for seed in episodes["mono"]],
            )
            for key in ("reached", "grasped")
        }
    return found


def paired_markdown(found: dict) -> list[str]:
    """The paired section of the report: per head and outcome, the rates, the difference with its
    interval and McNemar's p, what the budget could detect; and a one-line answer."""
    if not found:
        return []

    def pts(x):
        return "-" if not math.isfinite(x) else f"{100 * x:.0f}"

    lines = [
        "## Stereo minus mono, scene by scene",
        "",
        "| head | outcome | stereo | mono | stereo - mono (95% CI) | discordant (stereo / mono), exact McNemar p | smallest detectable |",
        "|---|---|---|---|---|---|---|",
    ]
    answers = []
    for head, outcomes in found.items():
        for key, d in outcomes.items():
            lines.append(
                f"| {head} | {key} | {pts(d['a'])}% ± {pts(d['a_sd'])} | {pts(d['b'])}% ± {pts(d['b_sd'])} | "
                f"{100 * d['difference']:+.1f} ({100 * d['low']:+.1f} to {100 * d['high']:+.1f}) | "
                f"{d['only_a']} / {d['only_b']}, p = {d['p']:.3g} | {pts(d['detectable'])} points |"
            )
        d = outcomes["reached"]
        if d["low"] > 0 or d["high"] < 0:
            answers.append(
                f"{head} head: stereo {'helps' if d['difference'] > 0 else 'hurts'} reach by "
                f"{100 * abs(d['difference']):.0f} points ({100 * d['low']:+.0f} to {100 * d['high']:+.0f})."
            )
        else:
            answers.append(
                f"{head} head: no difference in reach larger than {pts(d['detectable'])} points could be "
                f"found at this budget ({d['pairs']} scene x seed pairs)."
            )
    return [
        *lines,
        "",
        "Rates: mean ± standard deviation over seeds, in points. Interval: bootstrap over scenes (BCa) "
        "of each scene's difference averaged over seeds. Smallest detectable: at 80% power, two-sided 5%, "
        "for the discordance seen.",
        "",
        *answers,
        "",
    ]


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
    lines += ["", "Mean ± standard deviation over seeds.", ""]
    found = paired_modes(rows, out)
    lines += paired_markdown(found)
    lines += ["The runs:", ""]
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
    return {
        "report": report,
        "rows": rows,
        "paired": found,
        "mlflow_parent_run_id": pid,
        "path": str(out / "report.md"),
    }
