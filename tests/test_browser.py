"""Both UIs in a real browser (issue 15): the MLflow UI (as ``make ui`` runs it) shows a training
run's per-sample report, its worst-samples picture and its per-sample tables without any other
command, and (issue 26) the run's datasets, its registered model and an evaluation's episodes; optuna-dashboard (as ``make sweep-ui`` runs it) shows a sweep's study and trials. Servers on
127.0.0.1 started and stopped here, headless Chromium over the DevTools protocol, waits bounded."""

import pytest
from browser import BIN, CHROMIUM, Browser, Server, mlflow_ui

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed here (.ci/run installs it)"),
]


@pytest.fixture
def browser():
    b = Browser()
    yield b
    b.close()


def test_the_mlflow_ui_shows_a_fit_s_report_and_tables(browser, tiny_checkpoint, tmp_path):
    import shutil

    from mlflow import MlflowClient

    # The session's tiny fit, and nothing else: fit logs the report itself. A copy of its store
    # (its artifacts stay where they are, read only), as the evaluation below logs into it.
    db = tmp_path / "mlflow.db"
    shutil.copy(tiny_checkpoint.tracking_uri.removeprefix("sqlite:///"), db)
    run_id = tiny_checkpoint.run_id
    experiment = MlflowClient(f"sqlite:///{db}").get_run(run_id).info.experiment_id
    server = mlflow_ui(db, tmp_path / "ui.log").start()
    try:
        run_page = f"{server.url}/#/experiments/{experiment}/runs/{run_id}/artifacts"
        browser.goto(f"{run_page}/report/per_sample_report.html")
        # The report, previewed in the UI's sandboxed iframe: its three figures decoded.
        decoded = browser.wait_for(
            "document.title === 'clfnet per-sample report' && document.images.length === 3 && "
            "[...document.images].every(i => i.complete && i.naturalWidth > 0) && document.images.length",
            frames=True,
        )
        assert decoded == 3
        browser.wait_for(
            "['per_sample_report.html', 'worst_samples.png', 'per_sample']"
            ".every(name => document.body.innerText.includes(name))"
        )
        shot = browser.screenshot(tmp_path / "mlflow-ui-report.png")
        assert shot.stat().st_size > 20_000  # a rendered page, not a blank one
        # The per-sample table of the epoch, in MLflow's table format, shown by the UI.
        browser.goto(f"{run_page}/per_sample/epoch_000.json")
        browser.wait_for(
            "document.body.innerText.includes('epoch_000.json') && "
            "document.body.innerText.includes('target_visibility')"
        )
        browser.screenshot(tmp_path / "mlflow-ui-table.png")
        # Lineage (issue 26): the run's dataset inputs with their digest, its registered model's
        # version, and an evaluation's per-episode table.
        client = MlflowClient(f"sqlite:///{db}")
        digest = client.get_run(run_id).inputs.dataset_inputs[0].dataset.digest
        browser.goto(f"{server.url}/#/experiments/{experiment}/runs/{run_id}")
        browser.wait_for(
            f"document.body.innerText.includes('tiny.zarr[') && document.body.innerText.includes('{digest}')"
        )
        browser.screenshot(tmp_path / "mlflow-ui-datasets.png")
        browser.goto(f"{server.url}/#/models/clfnet-thesis-stereo")
        browser.wait_for("document.body.innerText.includes('Version 1')")
        browser.screenshot(tmp_path / "mlflow-ui-model.png")
        evaluation, experiment = evaluation_run(db, tmp_path / "evaluate")
        browser.goto(
            f"{server.url}/#/experiments/{experiment}/runs/{evaluation}/artifacts/episodes_table.json"
        )
        browser.wait_for(
            "['episodes_table.json', 'outcome', 'failure', 'position_error_m']"
            ".every(t => document.body.innerText.includes(t))"
        )
        browser.screenshot(tmp_path / "mlflow-ui-episodes.png")
    finally:
        server.stop()


def evaluation_run(db, out):
    """Two oracle episodes evaluated and logged into the store ``db``: the run and its experiment."""
    from helpers import evaluate
    from mlflow import MlflowClient

    from clfnet.control.controllers import OracleController
    from clfnet.control.episode import EpisodeConfig
    from clfnet.control.runner import episode_rows
    from clfnet.control.tracking import log_to_mlflow
    from clfnet.data.config import DatasetConfig
    from clfnet.sim.scene import CameraConfig, SimConfig

    dataset = DatasetConfig(samples=1, sim=SimConfig(camera=CameraConfig(width=64, height=48)))
    config = EpisodeConfig(time_limit=0.5)
    summary = evaluate(
        OracleController(**dataset.clf_scales),
        dataset,
        episodes=2,
        out_dir=out,
        config=config,
        record=1,
        progress=False,
    )
    run_id, _ = log_to_mlflow(summary, out, f"sqlite:///{db}", None, episode_rows(out))
    return run_id, MlflowClient(f"sqlite:///{db}").get_run(run_id).info.experiment_id


def test_optuna_dashboard_shows_the_sweep_and_its_trials(browser, tiny_store, tmp_path):
    from helpers import write_sweep

    from clfnet.sweep import load_sweep, sweep

    summary = sweep(load_sweep(write_sweep(tmp_path, tiny_store), {"trials": 2, "pruner": "none"}))
    journal = summary["storage"]
    command = [str(BIN / "optuna-dashboard"), journal, "--host", "127.0.0.1"]  # as make sweep-ui runs it
    server = Server(command, tmp_path / "dashboard.log", health="/api/studies").start()
    try:
        browser.goto(f"{server.url}/dashboard")
        browser.wait_for("document.body.innerText.includes('tiny')")
        browser.goto(f"{server.url}/dashboard/studies/0/trials")
        browser.wait_for("['2 Trials', 'Trial 0', 'Trial 1'].every(t => document.body.innerText.includes(t))")
        assert browser.screenshot(tmp_path / "optuna-dashboard.png").stat().st_size > 10_000
    finally:
        server.stop()
