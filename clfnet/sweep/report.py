"""The study in MLflow: its parent run, made once, and the report logged to it (best trial,
importances, history, every trial)."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from clfnet.servers import shown
from clfnet.sweep.config import SweepConfig
from clfnet.sweep.storage import BASELINE_KEY, open_storage
from clfnet.tracking import Tracking


def parent_run(study, config: SweepConfig, tracking: Tracking) -> str:
    """The study's MLflow parent run: made once, found again through a study user attribute."""
    run_id = study.user_attrs.get("mlflow_parent_run_id")
    if run_id:
        return run_id
    run_id = tracking.start(config.study, f"sweep-{config.study}", tags={"optuna.study": config.study})
    params = {
        "objective": config.objective,
        "direction": config.direction,
        "trials": config.trials,
        "max_epochs": config.max_epochs,
        "limit_train": config.limit_train,
        "sampler": config.sampler,
        "pruner": config.pruner,
        "base_config": config.base_config,
        **{f"space.{k}": f"{p.low}..{p.high}{' log' if p.log else ''}" for k, p in config.space.items()},
    }
    tracking.log(run_id, params=params)
    study.set_user_attr("mlflow_parent_run_id", run_id)
    return run_id


def sweep_markdown(summary: dict, importance_rows: list[str]) -> str:
    """The parent run's ``report.md``: the study, its trials by state, the best trial, importances."""
    states = ", ".join(f"{n} {state.lower()}" for state, n in summary["trials"].items() if n)
    lines = [
        f"# Sweep {summary['study']}",
        "",
        f"Objective `{summary['objective']}` ({summary['direction']}); "
        f"trials: {states}; storage `{summary['storage']}`.",
        "",
    ]
    if "best_value" in summary:
        lines += [
            f"Best: {summary['best_value']:.4g} (trial {summary['best_trial']}, MLflow run "
            f"{summary['best_mlflow_run_id']}).",
            "",
        ]
        if "baseline_value" in summary:
            lines += [
                f"Baseline, the base config's own values: {summary['baseline_value']:.4g} (trial "
                f"{summary['baseline_trial']}).",
                "",
            ]
        lines += [
            "| parameter | best value |",
            "|---|---|",
        ]
        lines += [f"| {k} | {v:.4g} |" for k, v in summary["best_params"].items()]
    else:
        lines.append("No trial completed: see the failed trials' runs.")
    lines += [
        "",
        "## Parameter importance (fANOVA)",
        "",
        *importance_rows,
        "",
        "`history.png`: the objective per trial; `importance.png`: the importances; `trials.csv`: every trial.",
    ]
    return "\n".join(lines) + "\n"


def study_summary(study, name: str, storage_url: str, config: SweepConfig) -> dict:
    """The study in numbers: its trials by state, the best trial, the parameters' importances."""
    import optuna
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    summary = {
        "study": name,
        "storage": shown(storage_url),
        "objective": config.objective,
        "direction": config.direction,
        "trials": {s.name: sum(t.state == s for t in trials) for s in TrialState},
    }
    if complete:
        summary["best_value"] = study.best_value
        summary["best_params"] = study.best_params
        summary["best_trial"] = study.best_trial.number
        summary["best_mlflow_run_id"] = study.best_trial.user_attrs.get("mlflow_run_id")
    baseline = [t for t in complete if t.user_attrs.get(BASELINE_KEY)]
    if baseline:  # the base config's values, what the search has to beat
        summary["baseline_value"], summary["baseline_trial"] = baseline[0].value, baseline[0].number
    importance = {}
    if len(complete) >= 2:
        try:
            importance = optuna.importance.get_param_importances(study)
        except (RuntimeError, ValueError) as err:  # too few distinct values
            summary["importance_error"] = str(err)
    summary["importance"] = importance
    return summary


def save_plots(study, out: Path, importance: bool) -> None:
    """``history.png`` and, where the importances were computed, ``importance.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna

    plots = {"history.png": optuna.visualization.matplotlib.plot_optimization_history}
    if importance:
        plots["importance.png"] = optuna.visualization.matplotlib.plot_param_importances
    for name, plot in plots.items():
        ax = plot(study)
        ax.figure.tight_layout()
        ax.figure.savefig(out / name, dpi=110)
        plt.close(ax.figure)


def report(
    config: SweepConfig, storage_url: str, name: str, uri: str, closed_loop: dict | None = None
) -> dict:
    """Best params, parameter importances and the optimisation history, logged to the parent run;
    with ``closed_loop`` (rows, table, episodes, seed and the section's markdown, of
    :mod:`clfnet.sweep.closed_loop`) also the trials' closed-loop rates and each validation
    metric's correlation with them."""
    import optuna

    study = optuna.load_study(study_name=name, storage=open_storage(storage_url))
    summary = study_summary(study, name, storage_url, config)
    complete = "best_value" in summary
    parent = study.user_attrs.get("mlflow_parent_run_id")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        (out / "best_params.json").write_text(json.dumps(summary, indent=2))
        rows = ["| parameter | importance |", "|---|---|"] + [
            f"| {k} | {v:.3f} |" for k, v in summary["importance"].items()
        ]
        (out / "importance.md").write_text("\n".join(rows) + "\n")
        markdown = sweep_markdown(summary, rows)
        if closed_loop is not None:
            markdown += "\n" + write_closed_loop(out, config.objective, **closed_loop)
            summary["closed_loop"] = closed_loop["table"]
        (out / "report.md").write_text(markdown)  # what the MLflow UI shows first
        study.trials_dataframe().to_csv(out / "trials.csv", index=False)
        if complete:
            save_plots(study, out, bool(summary["importance"]))
        if parent:
            tracking = Tracking(uri)
            tracking.client.log_artifacts(parent, str(out))
            metrics = {f"trials_{state.lower()}": n for state, n in summary["trials"].items()}
            metrics["best_value"] = summary.get("best_value")
            tracking.log(parent, metrics=metrics)
    summary["mlflow_parent_run_id"] = parent
    return summary


def write_closed_loop(
    out: Path, objective: str, rows: list, table: list, episodes: int, seed: int, markdown: str
) -> str:
    """``closed_loop.csv`` (a row per trial), ``closed_loop.json`` (the correlations) and
    ``closed_loop.png`` (the objective against reach, per trial) in ``out``; returns the report's
    section, ``markdown`` (:func:`clfnet.sweep.closed_loop.correlation_markdown`)."""
    import csv

    import matplotlib.pyplot as plt

    with open(out / "closed_loop.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["trial"])
        writer.writeheader()
        writer.writerows(rows)
    (out / "closed_loop.json").write_text(json.dumps(table, indent=2))
    metric = objective if objective.startswith("val/") else "val/mse_dV"
    fig, ax = plt.subplots(figsize=(5, 3.6))
    ax.scatter([r[metric] for r in rows], [100 * r["reach_rate"] for r in rows], label="reach")
    ax.scatter([r[metric] for r in rows], [100 * r["grasp_rate"] for r in rows], marker="x", label="grasp")
    for r in rows:
        ax.annotate(
            str(r["trial"]),
            (r[metric], 100 * r["reach_rate"]),
            fontsize=7,
            xytext=(3, 3),
            textcoords="offset points",
        )
    ax.set_xlabel(f"{metric} (last epoch)")
    ax.set_ylabel(f"% of {episodes} held-out scenes (seed {seed})")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "closed_loop.png", dpi=110)
    plt.close(fig)
    return markdown
