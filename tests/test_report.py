import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import mlflow
import numpy as np
import pandas as pd
import pytest
from cli import clfnet
from helpers import tiny_train_config

from clfnet.report import correlations, inspect_run, persistent_outliers

NOTEBOOK = Path(__file__).parent.parent / "notebooks" / "inspect_per_sample_losses.ipynb"


def synthetic_tables(epochs=4, n=30):
    rng = np.random.default_rng(0)
    frames = []
    for e in range(epochs):
        loss = rng.uniform(0, 1, n)
        loss[7] = 10 + e  # sample 7 is the worst every epoch
        loss[11] = 5 if e % 2 else 0.1  # sample 11 every other epoch
        frames.append(
            pd.DataFrame(
                {
                    "epoch": e,
                    "index": np.arange(n),
                    "loss": loss,
                    "l_d_V": loss / 2,
                    "l_d_grad": loss / 3,
                    "l_c": loss / 4,
                    "V_true": 1 + loss,
                    "V_pred": loss,
                    "grad_error": loss,
                    "cosine": 0.5,
                    "margin": np.where(np.arange(n) % 3 == 0, np.inf, 1 / (1 + loss)),
                    "target_visibility": 1.0,
                    "distance": loss / 10,
                    "target": 0,
                }
            )
        )
    return pd.concat(frames, ignore_index=True)


def test_persistent_outliers_count_epochs_in_the_worst_k():
    out = persistent_outliers(synthetic_tables(), k=2)
    assert out.index[0] == 7 and out.loc[7, "epochs_in_worst_k"] == 4
    assert out.loc[11, "epochs_in_worst_k"] == 2 and out.index[1] == 11
    assert out["epochs"].iloc[0] == 4
    rho = correlations(synthetic_tables().query("epoch == 3"))
    assert rho.loc["V_true", "loss"] == pytest.approx(1.0)  # V_true = 1 + loss: perfectly ranked
    assert rho.loc["margin", "loss"] == pytest.approx(-1.0)  # finite margins fall with the loss


@pytest.fixture(scope="module")
def tiny_run(tiny_store, tmp_path_factory):
    from clfnet.lit.config import load_config
    from clfnet.lit.run import fit

    root = tmp_path_factory.mktemp("report")
    uri = f"sqlite:///{root}/mlflow.db"
    cfg = tiny_train_config(
        tiny_store,
        root,
        trainer={"max_epochs": 3, "limit_train_batches": 1},
        run={"tracking_uri": uri, "top_k": 2},
    )
    result = fit(load_config(overrides=cfg))
    return result.run_id, uri, root


@pytest.mark.slow
def test_fit_ends_with_the_report_tables_and_worst_samples_in_its_run(tiny_run, tmp_path):
    # (defined before the inspect test, which logs the report again: this checks what fit alone did)
    run_id, uri, _ = tiny_run
    client = mlflow.MlflowClient(uri)
    names = {a.path for a in client.list_artifacts(run_id, "report")}
    assert names == {"report/per_sample_report.html", "report/worst_samples.png"}
    local = client.download_artifacts(run_id, "report", str(tmp_path))
    assert "Persistent outliers" in (Path(local) / "per_sample_report.html").read_text()
    from PIL import Image

    assert Image.open(Path(local) / "worst_samples.png").size[0] > 100  # a real picture
    tables = {a.path for a in client.list_artifacts(run_id, "per_sample")}
    assert {f"per_sample/epoch_{e:03d}.json" for e in range(3)} <= tables  # MLflow's table format
    experiment = client.get_run(run_id).info.experiment_id
    table = client.load_table(experiment, "per_sample/epoch_002.json", run_ids=[run_id])
    parquet = pd.read_parquet(
        client.download_artifacts(run_id, "per_sample/epoch_002.parquet", str(tmp_path))
    )
    assert sorted(table["index"]) == sorted(parquet["index"]) and set(table.columns) >= set(parquet.columns)
    worst = [int(i) for i in client.get_run(run_id).data.tags["worst_val_samples"].split(",")]
    assert worst == list(parquet.nlargest(2, "loss")["index"])


def test_a_report_that_cannot_be_built_only_warns(tmp_path):
    from clfnet.lit.lifecycle import log_report
    from clfnet.tracking import Tracking

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    run_id = Tracking(uri).start("test", "no-tables")  # a run that logged no per-sample table
    with pytest.warns(UserWarning, match=f"report of run {run_id} was not built.*clfnet inspect {run_id}"):
        log_report(run_id, uri, tmp_path, k=2)


@pytest.mark.slow
def test_inspect_writes_the_report_and_logs_it_to_the_run(tiny_run, tmp_path):
    run_id, uri, _ = tiny_run
    out = inspect_run(run_id, uri, tmp_path / "report.html", k=2)
    page = out.read_text()
    for anchor in ("id='distribution'", "id='factors'", "id='strip'", "Persistent outliers", "Spearman"):
        assert anchor in page, anchor
    assert len(re.findall(r"data:image/png;base64,", page)) == 3
    names = [a.path for a in mlflow.MlflowClient(uri).list_artifacts(run_id, "report")]
    assert names == ["report/per_sample_report.html", "report/worst_samples.png"]
    result = clfnet("inspect", "0123456789abcdef", "--tracking-uri", uri, "--no-log", timeout=60)
    assert result.returncode == 2 and "no run 0123456789abcdef" in result.stderr


@pytest.mark.slow
def test_the_notebook_runs_against_a_tiny_run(tiny_run):
    import nbformat
    from nbclient import NotebookClient

    run_id, uri, root = tiny_run
    nb = nbformat.read(NOTEBOOK, as_version=4)
    env = {"CLFNET_RUN_ID": run_id, "MLFLOW_TRACKING_URI": uri, "CLFNET_TOP_K": "2"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # the kernel inherits this process's environment
    try:
        NotebookClient(
            nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(root)}}
        ).execute()
    finally:
        for k, v in old.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert sum("image/png" in o.get("data", {}) for o in outputs) == 3  # distribution, factors, strip
    html = "".join(o.get("data", {}).get("text/html", "") for o in outputs)
    assert "epochs_in_worst_k" in html


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed here (.ci/run installs it)")
def test_the_report_renders_in_headless_chromium(tiny_run, tmp_path):
    run_id, uri, _ = tiny_run
    report = inspect_run(run_id, uri, tmp_path / "report.html", k=2, log=False)
    # The probe is the test's: a copy of the report with a script that counts the decoded images.
    out = tmp_path / "probed.html"
    probe = (
        "<script>window.addEventListener('load', () => { document.body.dataset.imagesRendered = "
        "[...document.images].filter(i => i.complete && i.naturalWidth > 0).length; });</script>"
    )
    out.write_text(report.read_text().replace("</body>", probe + "</body>"))
    assert "<script" not in report.read_text()
    flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--virtual-time-budget=10000",
    ]
    dom = subprocess.run(
        [CHROMIUM, *flags, "--dump-dom", out.resolve().as_uri()], capture_output=True, text=True, timeout=120
    ).stdout
    assert 'data-images-rendered="3"' in dom  # the three figures decoded as images
    shot = tmp_path / "shot.png"
    subprocess.run(
        [CHROMIUM, *flags, f"--screenshot={shot}", "--window-size=1200,900", out.resolve().as_uri()],
        capture_output=True,
        timeout=120,
    )
    from PIL import Image

    pixels = np.asarray(Image.open(shot).convert("L"))
    assert pixels.std() > 10  # a page with plots on it, not a blank one


def test_a_table_per_epoch_fits_mlflow_s_index_of_tables_past_its_8000_characters(tmp_path):
    """MLflow alone fails at about the 143rd table of a run (its index tag is cut, then unparsable):
    a fit of 150 epochs must not crash, and the newest tables stay viewable."""
    from clfnet.tracking import TABLES_KEPT, TABLES_TAG, log_table

    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    experiment = client.create_experiment("tables", artifact_location=(tmp_path / "artifacts").as_uri())
    run_id = client.create_run(experiment).info.run_id
    epochs = 150
    for epoch in range(epochs):
        log_table(
            client,
            run_id,
            pd.DataFrame({"epoch": [epoch] * 2, "loss": [0.5, 1.5]}),
            f"t/epoch_{epoch:03d}.json",
        )
    index = json.loads(client.get_run(run_id).data.tags[TABLES_TAG])
    assert [e["path"] for e in index] == [
        f"t/epoch_{e:03d}.json" for e in range(epochs - TABLES_KEPT, epochs)
    ]
    newest = client.load_table(experiment, f"t/epoch_{epochs - 1:03d}.json", run_ids=[run_id])
    assert newest["epoch"].tolist() == [epochs - 1] * 2
    assert len(client.list_artifacts(run_id, "t")) == epochs  # the older tables are still files of the run
