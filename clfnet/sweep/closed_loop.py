"""Which objective finds better controllers: every finished trial's model drives the same scenes,
and each validation metric is ranked against the trials' closed-loop reach and grasp rates
(Spearman's rho, scipy.stats).

The scenes are held-out layouts of a seed of their own (:data:`SELECTION_SEED`), never those of
the final comparison (seed 0, ``make learn-cpu``): a model chosen on a scene set would look better
on that set than it is.
"""

from __future__ import annotations

import math
from pathlib import Path

#: The validation metrics ranked against the closed loop, and which way is better.
METRICS = {
    "val/loss": "minimize",
    "val/mse_dV": "minimize",
    "val/mse_V": "minimize",
    "val/cosine": "maximize",
    "val/descent_fraction": "maximize",
    "val/position_error_m": "minimize",
    "val/yaw_error_deg": "minimize",
}
OUTCOMES = ("reach_rate", "grasp_rate")
SELECTION_SEED = 2  # the held-out scenes the trials are driven in (seed 0 and 1 are the reports')


def trial_checkpoint(root: str | Path, study: str, number: int) -> Path:
    """Where a trial's fit left its ``last.ckpt`` (its run is named by :func:`trial_config`), for a
    trial that did not record it (its user attribute ``checkpoint``)."""
    return Path(root) / "checkpoints" / f"{study}-trial{number:04d}" / "last.ckpt"


def drive_trial(
    checkpoint: str | Path,
    root: str | Path,
    study: str,
    number: int,
    episodes: int,
    seed: int = SELECTION_SEED,
    workers: int = 1,
    episode=None,
    rung: int | None = None,
) -> dict:
    """Trial ``number``'s last checkpoint in ``episodes`` held-out scenes of ``seed``; the evaluation's
    summary. It is kept in ``root/sweeps/<study>/trialNNNN-heldout-seedS`` (``trialNNNN-rungK-...``
    for a lower rung's model) and resumes there, so the ``closed_loop_reach`` objective and
    ``--closed-loop`` drive a trial once."""
    from clfnet.control.controllers import LearnedController
    from clfnet.control.episode import EpisodeConfig
    from clfnet.control.runner import Evaluation

    checkpoint = Path(checkpoint)
    if not checkpoint.is_file():
        raise ValueError(f"trial {number} finished but its checkpoint is not at {checkpoint}")
    controller = LearnedController.load(checkpoint)
    evaluation = Evaluation(
        controller.dataset,
        episodes,
        Path(root)
        / "sweeps"
        / study
        / f"trial{number:04d}{'' if rung is None else f'-rung{rung}'}-heldout-seed{seed}",
        seed=seed,
        config=episode or EpisodeConfig(),
        record=0,
        progress=False,
        workers=workers,
    )
    return evaluation.run(controller).summary


def drive_trials(
    study,
    root: str | Path,
    uri: str,
    episodes: int,
    seed: int = SELECTION_SEED,
    workers: int = 1,
    episode=None,
) -> list[dict]:
    """Every COMPLETE trial's last checkpoint in ``episodes`` held-out scenes of ``seed``: one row
    per trial with its number, parameters, final validation metrics and closed-loop rates. Each
    evaluation goes to ``root/sweeps/<study>/trialNNNN`` and resumes there (a rerun reads it back);
    its rates are logged to the trial's MLflow run as ``closed_loop/<rate>``. ``episode``: the
    :class:`~clfnet.control.episode.EpisodeConfig` (default: evaluate's)."""
    from mlflow import MlflowClient
    from optuna.trial import TrialState

    client = MlflowClient(uri)
    rows = []
    complete = [t for t in study.get_trials(deepcopy=False) if t.state == TrialState.COMPLETE]
    for k, trial in enumerate(complete, 1):
        print(f"closed loop {k}/{len(complete)}: trial {trial.number}, {episodes} episodes", flush=True)
        checkpoint = trial.user_attrs.get("checkpoint") or trial_checkpoint(
            root, study.study_name, trial.number
        )
        summary = drive_trial(
            checkpoint, root, study.study_name, trial.number, episodes, seed, workers, episode
        )
        run_id = trial.user_attrs.get("mlflow_run_id")
        metrics = client.get_run(run_id).data.metrics if run_id else {}
        if run_id:
            for name in OUTCOMES:
                client.log_metric(run_id, f"closed_loop/{name}", summary[name])
        rows.append(
            {
                "trial": trial.number,
                **{f"param:{k}": v for k, v in trial.params.items()},
                **{name: metrics.get(name, math.nan) for name in METRICS},
                **{name: summary[name] for name in OUTCOMES},
            }
        )
    return rows


def correlations(rows: list[dict]) -> list[dict]:
    """Per metric, Spearman's rho (with its p-value) between how good the metric is (its sign
    turned for a metric to minimise, so that a positive rho means "better on validation, better
    in the loop") and each closed-loop rate, over the trials where both are finite. A metric or
    rate that does not vary has no rank correlation: rho is NaN."""
    import warnings

    import numpy as np
    from scipy import stats

    table = []
    for metric, direction in METRICS.items():
        sign = -1.0 if direction == "minimize" else 1.0
        row = {"metric": metric}
        for outcome in OUTCOMES:
            pairs = np.array(
                [(r[metric], r[outcome]) for r in rows if math.isfinite(r.get(metric, math.nan))],
                dtype=float,
            ).reshape(-1, 2)
            row["n"] = len(pairs)
            rho = p = math.nan
            if len(pairs) >= 3 and np.ptp(pairs[:, 0]) > 0 and np.ptp(pairs[:, 1]) > 0:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    result = stats.spearmanr(sign * pairs[:, 0], pairs[:, 1])
                rho, p = float(result.statistic), float(result.pvalue)
            row[f"{outcome}_rho"], row[f"{outcome}_p"] = rho, p
        table.append(row)
    return table


def best_predictor(table: list[dict], outcome: str = "reach_rate") -> dict | None:
    """The metric whose goodness ranks the trials' ``outcome`` best (the largest rho), or None when
    no metric has a positive one."""
    ranked = [r for r in table if math.isfinite(r[f"{outcome}_rho"]) and r[f"{outcome}_rho"] > 0]
    return max(ranked, key=lambda r: r[f"{outcome}_rho"], default=None)


def correlation_markdown(rows: list[dict], table: list[dict], episodes: int, seed: int) -> str:
    """The closed-loop section of the sweep's ``report.md``: each trial, then the correlations."""

    def cell(value, fmt):
        return "-" if value is None or not math.isfinite(value) else fmt.format(value)

    lines = [
        "## The closed loop",
        "",
        f"Each finished trial's last checkpoint drove {episodes} held-out scenes of seed {seed}.",
        "",
        "| trial | reach | grasp | " + " | ".join(m.removeprefix("val/") for m in METRICS) + " |",
        "|---" * (3 + len(METRICS)) + "|",
    ]
    for r in sorted(rows, key=lambda r: -r["reach_rate"]):
        values = " | ".join(cell(r[m], "{:.4g}") for m in METRICS)
        lines.append(f"| {r['trial']} | {r['reach_rate']:.0%} | {r['grasp_rate']:.0%} | {values} |")
    lines += [
        "",
        "Spearman's rho of each metric's goodness (its sign turned where lower is better) with the "
        "closed loop, across trials (p-value in brackets):",
        "",
        "| metric | n | reach rho | grasp rho |",
        "|---|---|---|---|",
    ]
    for r in table:
        reach = f"{cell(r['reach_rate_rho'], '{:+.2f}')} ({cell(r['reach_rate_p'], '{:.2g}')})"
        grasp = f"{cell(r['grasp_rate_rho'], '{:+.2f}')} ({cell(r['grasp_rate_p'], '{:.2g}')})"
        lines.append(f"| {r['metric']} | {r['n']} | {reach} | {grasp} |")
    best = best_predictor(table)
    lines += [
        "",
        f"Best predictor of reach: `{best['metric']}` (rho {best['reach_rate_rho']:+.2f})."
        if best
        else "No validation metric ranks the trials' reach.",
    ]
    return "\n".join(lines) + "\n"


def closed_loop(
    config,
    episodes: int,
    seed: int = SELECTION_SEED,
    workers: int = 1,
    storage: str | None = None,
    study_name: str | None = None,
    tracking_uri: str | None = None,
    episode=None,
) -> dict:
    """Drive the study's finished trials (:func:`drive_trials`), rank the metrics against them, and
    log the sweep's report again with its closed-loop section; returns the report's summary."""
    import dataclasses

    import optuna

    from clfnet.sweep.report import report
    from clfnet.sweep.storage import default_storage, open_storage
    from clfnet.tracking import resolve_tracking_uri

    name = study_name or config.study
    storage_url = storage or default_storage(config)
    uri = resolve_tracking_uri(tracking_uri, config.root)
    study = optuna.load_study(study_name=name, storage=open_storage(storage_url))
    rows = drive_trials(study, config.root, uri, episodes, seed, workers, episode)
    table = correlations(rows)
    markdown = correlation_markdown(rows, table, episodes, seed)
    found = {"rows": rows, "table": table, "episodes": episodes, "seed": seed, "markdown": markdown}
    return report(dataclasses.replace(config, study=name), storage_url, name, uri, closed_loop=found)
