"""MLflow for every layer: the tracking URI, the health check, experiments and the run lifecycle.

Training logs through Lightning's ``MLFlowLogger`` (:func:`clfnet.lit.run.fit`); the runs that
are not a training (a sweep's parent and trials, an evaluation, a comparison) start and end
here, so every run is tagged with the commit that made it and ends with a status that says how.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import time
from contextlib import contextmanager
from pathlib import Path

from clfnet.config import flatten  # noqa: F401  (re-exported: MLflow params are the flat config)

DEFAULT_ROOT = "runs"
#: The validation metrics a fit reports per epoch and a registered model version carries as tags.
HEADLINE_VAL_METRICS = (
    "val/loss",
    "val/mse_V",
    "val/mse_dV",
    "val/cosine",
    "val/position_error_m",
    "val/yaw_error_deg",
    "val/presence_accuracy",
)
PARENT_TAG = "mlflow.parentRunId"


def resolve_tracking_uri(explicit: str | None = None, root: str | os.PathLike = DEFAULT_ROOT) -> str:
    """``explicit``, else ``$MLFLOW_TRACKING_URI``, else the embedded ``sqlite:///<root>/mlflow.db``."""
    uri = explicit or os.environ.get("MLFLOW_TRACKING_URI")
    if uri:
        return uri
    return f"sqlite:///{Path(root).resolve() / 'mlflow.db'}"


def artifact_location(uri: str) -> str | None:
    """Where a new experiment keeps its artifacts: beside an SQLite store, else the server's choice."""
    if uri.startswith("sqlite:///"):
        db = Path(uri[len("sqlite:///") :])
        db.parent.mkdir(parents=True, exist_ok=True)
        return (db.parent / "artifacts").as_uri()
    return None


def check_tracking(uri: str, timeout: float = 5.0) -> None:
    """Fail fast (seconds, not minutes of retries) when a tracking server does not answer."""
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "20")
    if not uri.startswith(("http://", "https://")):
        return
    import urllib.error
    import urllib.request

    try:
        urllib.request.urlopen(f"{uri.rstrip('/')}/health", timeout=timeout)
    except (urllib.error.URLError, OSError) as err:
        raise ValueError(
            f"the MLflow tracking server {uri} does not answer ({err}); start it or unset MLFLOW_TRACKING_URI"
        ) from None


def git_commit() -> str:
    """The commit of this clfnet checkout, ``-dirty`` when it has changes; ``unknown`` outside git."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain"], cwd=here, capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    if sha.returncode != 0:
        return "unknown"
    return sha.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def unreachable(err: BaseException) -> bool:
    """Whether ``err`` is the tracking server not answering (MLflow's REST client reports a failed
    request, after its retries, as ``API request to ... failed``)."""
    from mlflow.exceptions import MlflowException

    return isinstance(err, MlflowException) and "API request to" in str(err)


TABLES_TAG = "mlflow.loggedArtifacts"  # MLflow's index of a run's tables, a tag of <= 8,000 characters
TABLES_KEPT = 100


def log_table(client, run_id: str, table, path: str, keep: int = TABLES_KEPT) -> None:
    """``client.log_table``, with the run's index of tables kept to the newest ``keep`` entries.

    MLflow appends every table to one tag, cuts it at 8,000 characters and then fails to parse it:
    a fit that logs a table per epoch would crash at about epoch 143. Tables dropped from the index
    stay in the run as files; only the UI's table view and ``load_table`` forget them."""
    index = json.loads(client.get_run(run_id).data.tags.get(TABLES_TAG, "[]"))
    if len(index) >= keep:
        client.set_tag(run_id, TABLES_TAG, json.dumps(index[len(index) - keep + 1 :]))
    client.log_table(run_id, table, path)


class Tracking:
    """One tracking store (checked once) and the runs clfnet starts in it."""

    def __init__(self, uri: str):
        from mlflow import MlflowClient

        check_tracking(uri)
        self.uri = uri
        self.client = MlflowClient(uri)

    def experiment(self, name: str) -> str:
        """The id of experiment ``name``, made if missing."""
        found = self.client.get_experiment_by_name(name)
        if found is not None:
            return found.experiment_id
        return self.client.create_experiment(name, artifact_location=artifact_location(self.uri))

    def start(
        self, experiment: str, name: str, *, parent: str | None = None, tags: dict | None = None
    ) -> str:
        """A new run (its id), tagged with its name, its parent run and the clfnet commit."""
        tags = {"mlflow.runName": name, "clfnet.git_commit": git_commit(), **(tags or {})}
        if parent:
            tags[PARENT_TAG] = parent
        return self.client.create_run(self.experiment(experiment), tags=tags).info.run_id

    def log(self, run_id: str, *, metrics: dict | None = None, params: dict | None = None) -> None:
        """Metrics (the finite numbers of ``metrics``) and params (as text) in one batch."""
        from mlflow.entities import Metric, Param

        now = int(time.time() * 1000)
        finite = {k: float(v) for k, v in (metrics or {}).items() if v is not None and math.isfinite(v)}
        self.client.log_batch(
            run_id,
            metrics=[Metric(k, v, now, 0) for k, v in finite.items()],
            params=[Param(k, str(v)) for k, v in (params or {}).items()],
        )

    def end(self, run_id: str, status: str = "FINISHED") -> None:
        self.client.set_terminated(run_id, status)

    @contextmanager
    def run(self, experiment: str, name: str, **kwargs):
        """``start`` ... ``end``: FINISHED, KILLED on Ctrl-C, FAILED on an error."""
        run_id = self.start(experiment, name, **kwargs)
        try:
            yield run_id
        except BaseException as err:
            self.end(run_id, "KILLED" if isinstance(err, KeyboardInterrupt) else "FAILED")
            raise
        self.end(run_id)
