"""An evaluation as an MLflow run of its own: its metrics and files, its scene set as a dataset
input, a table with a row per episode, tagged with the training run and model version."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from clfnet.control.report import episode_table

EVALUATE_EXPERIMENT = "clfnet-evaluate"
EPISODES_TABLE = "episodes_table.json"  # the evaluation run's MLflow table, a row per episode


def log_to_mlflow(
    summary: dict,
    out_dir: str | Path,
    uri: str,
    training_run_id: str | None,
    rows: list[dict],
    model_version: str | None = None,
    parent: str | None = None,
) -> tuple[str, bool]:
    """One MLflow run for one evaluation: its metrics and files, its scene set as a dataset input,
    a table with a row per episode (``episodes_table.json``), tagged with (and so linked to) the
    training run and the model version (and, given, a child of the run ``parent``). The run's id, and whether it was logged now: an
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
    if "perturbation" in summary:  # a cell of a robustness suite
        name += f"-{summary['perturbation']['factor']}={summary['perturbation']['severity']:g}"
    with tracking.run(EVALUATE_EXPERIMENT, name, tags=tags, parent=parent) as run_id:
        tracking.log(run_id, metrics=metrics, params=params)
        log_inputs(tracking.client, run_id, [(scenes, "evaluation")])
        log_table(tracking.client, run_id, episode_table(rows, summary, out_dir), EPISODES_TABLE)
        tracking.client.log_artifacts(run_id, str(out_dir))
    return run_id, True
