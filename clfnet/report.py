"""Per-sample validation loss inspection (``clfnet inspect RUN_ID``): why do some samples keep failing?

Reads the per-epoch tables a training run logged (``per_sample/epoch_NNN.parquet``) and writes
one self-contained HTML file (figures inlined as PNG), also logged to the run as
``report/per_sample_report.html``:

- the loss distribution of every epoch;
- the persistent outliers: samples in the worst k of many epochs (the thesis's unexplained ones);
- loss against the margin of the min (samples near its switching ridge, where the true
  gradient jumps), the target's visibility (occluded or out of view), V, and distance to target,
  with rank correlations;
- image strips of the worst samples with their labels and predictions.

The notebook ``notebooks/inspect_per_sample_losses.ipynb`` calls the same functions.
"""

from __future__ import annotations

import base64
import html
import io
import re
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

#: What a loss is set against, and how the axis is drawn.
FACTORS = {
    "margin": ("margin V(2) - V(1) (inf: one cube)", "log"),
    "target_visibility": ("target visibility (worse camera)", "linear"),
    "V_true": ("true V", "log"),
    "distance": ("tool to target distance (m)", "linear"),
}


def load_tables(run_id: str, tracking_uri: str) -> tuple[pd.DataFrame, dict]:
    """Every per-sample table of ``run_id`` in one frame (column ``epoch``), and the run's params."""
    import mlflow

    client = mlflow.MlflowClient(tracking_uri)
    try:
        run = client.get_run(run_id)
    except mlflow.exceptions.MlflowException as err:
        raise ValueError(f"no run {run_id} in {tracking_uri}: {err.message}") from None
    names = sorted(a.path for a in client.list_artifacts(run_id, "per_sample") if a.path.endswith(".parquet"))
    if not names:
        raise ValueError(f"run {run_id} has no per-sample tables (per_sample/epoch_NNN.parquet) yet")
    with tempfile.TemporaryDirectory() as tmp:
        frames = [
            pd.read_parquet(
                mlflow.artifacts.download_artifacts(
                    run_id=run_id, artifact_path=name, dst_path=tmp, tracking_uri=tracking_uri
                )
            )
            for name in names
        ]
    return pd.concat(frames, ignore_index=True), dict(run.data.params)


def persistent_outliers(tables: pd.DataFrame, k: int = 20) -> pd.DataFrame:
    """Samples by how many epochs they spent in that epoch's worst ``k``, then by mean loss."""
    worst = tables.sort_values("loss", ascending=False).groupby("epoch").head(k)
    counts = worst.groupby("index").size().rename("epochs_in_worst_k")
    last = tables[tables["epoch"] == tables["epoch"].max()].set_index("index")
    mean = tables.groupby("index")["loss"].mean().rename("mean_loss")
    out = pd.concat([counts, mean], axis=1, join="inner")
    cols = ["V_true", "V_pred", "grad_error", "cosine", "margin", "target_visibility", "distance", "target"]
    out = out.join(last[[c for c in cols if c in last]])
    out["epochs"] = tables["epoch"].nunique()
    return out.sort_values(["epochs_in_worst_k", "mean_loss"], ascending=False)


def correlations(last: pd.DataFrame) -> pd.DataFrame:
    """Spearman rank correlation of the loss terms with each factor (finite values only)."""
    rows = []
    for factor in FACTORS:
        x = last[factor].replace([np.inf, -np.inf], np.nan)
        for term in ("loss", "l_d_V", "l_d_grad", "l_c"):
            ok = x.notna()
            rho = last.loc[ok, term].rank().corr(x[ok].rank()) if ok.sum() > 2 else np.nan
            rows.append({"factor": factor, "term": term, "spearman": rho, "samples": int(ok.sum())})
    return pd.DataFrame(rows).pivot(index="factor", columns="term", values="spearman")


def _png(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_distribution(tables: pd.DataFrame) -> str:
    plt = _plt()
    epochs = sorted(tables["epoch"].unique())
    fig, ax = plt.subplots(figsize=(max(5, 0.6 * len(epochs) + 2), 3.5))
    data = [np.log10(np.maximum(tables.loc[tables["epoch"] == e, "loss"].to_numpy(), 1e-8)) for e in epochs]
    ax.boxplot(data, positions=range(len(epochs)), whis=(5, 95), showfliers=True)
    ax.set_xticks(range(len(epochs)), [str(e) for e in epochs])
    ax.set_xlabel("epoch")
    ax.set_ylabel("log10 validation loss per sample")
    ax.set_title("per-sample loss by epoch (box: quartiles, whiskers: 5-95%)")
    return _png(fig)


def figure_factors(last: pd.DataFrame, worst: set[int]) -> str:
    plt = _plt()
    fig, axes = plt.subplots(1, len(FACTORS), figsize=(4 * len(FACTORS), 3.4), sharey=True)
    bad = last["index"].isin(worst).to_numpy()
    for ax, (factor, (label, scale)) in zip(axes, FACTORS.items(), strict=True):
        x = last[factor].to_numpy(dtype=float)
        if scale == "log":
            finite = np.isfinite(x) & (x > 0)
            edge = np.nanmax(x[finite]) * 3 if finite.any() else 1.0
            x = np.where(np.isinf(x), edge, np.maximum(x, 1e-6))  # inf (one cube) at the right edge
            ax.set_xscale("log")
        ax.scatter(x[~bad], last["loss"][~bad], s=8, alpha=0.5, label="sample")
        ax.scatter(x[bad], last["loss"][bad], s=14, color="tab:red", label="persistent outlier")
        ax.set_xlabel(label)
        ax.set_yscale("log")
    axes[0].set_ylabel("validation loss (last epoch)")
    axes[0].legend(fontsize=8)
    return _png(fig)


def image_strip(dataset_path: str | None, rows: pd.DataFrame) -> str | None:
    """Left and right images of ``rows`` (one column each) with labels and predictions."""

    from clfnet.data.store import StoreError, open_store

    if not dataset_path or not Path(dataset_path).exists():
        return None
    try:
        group = open_store(dataset_path)  # a clfnet store of this schema, or no strip
    except StoreError:
        return None
    plt = _plt()
    n = len(rows)
    fig, axes = plt.subplots(2, n, figsize=(2.6 * n, 4.6), squeeze=False)
    for j, (_, r) in enumerate(rows.iterrows()):
        i = int(r["index"])
        for m, view in enumerate(("left", "right")):
            ax = axes[m, j]
            ax.imshow(group[view][i])
            ax.set_xticks([])
            ax.set_yticks([])
        axes[0, j].set_title(f"#{i}  loss {r['loss']:.3g}", fontsize=8)
        axes[1, j].set_xlabel(
            f"V {r['V_true']:.3g} -> {r['V_pred']:.3g}\n|dV err| {r['grad_error']:.3g}  cos {r['cosine']:.2f}\n"
            f"margin {r['margin']:.3g}  vis {r['target_visibility']:.2f}",
            fontsize=7,
        )
    return _png(fig)


def _table_html(df: pd.DataFrame) -> str:
    return df.to_html(float_format=lambda v: f"{v:.4g}", border=0, classes="t")


def build_report(
    tables: pd.DataFrame, params: dict, run_id: str, k: int = 20, strip: int = 8
) -> tuple[str, str | None]:
    """The HTML report (a string, images inlined) and the image strip of the worst samples (a
    base64 PNG, None without the dataset)."""
    last_epoch = int(tables["epoch"].max())
    last = tables[tables["epoch"] == last_epoch]
    outliers = persistent_outliers(tables, k)
    persistent = outliers[outliers["epochs_in_worst_k"] >= max(2, 0.5 * outliers["epochs"].iloc[0])]
    worst_rows = last.nlargest(strip, "loss")
    dataset = params.get("data.val_path") if params.get("data.val_path") not in (None, "None") else None
    strip_png = image_strip(dataset or params.get("dataset.path"), worst_rows)
    summary = tables.groupby("epoch")["loss"].describe(percentiles=[0.5, 0.95])[
        ["count", "50%", "95%", "max"]
    ]
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>clfnet per-sample report</title>",
        "<style>body{font-family:sans-serif;margin:2em;max-width:1400px} img{max-width:100%}"
        " table.t{border-collapse:collapse;font-size:12px} table.t td,table.t th{padding:2px 8px;"
        "border-bottom:1px solid #ddd;text-align:right}</style></head><body>",
        f"<h1>Per-sample validation losses of run {html.escape(run_id)}</h1>",
        f"<p>mode {html.escape(params.get('data.mode', '?'))}, dataset "
        f"{html.escape(str(params.get('dataset.path', '?')))} (config {html.escape(params.get('dataset.config_hash', '?')[:12])}), "
        f"{len(last)} validation samples, epochs 0-{last_epoch}; loss weights alpha {params.get('loss.alpha')}, "
        f"beta {params.get('loss.beta')}, gamma {params.get('loss.gamma')}, dtheta {params.get('loss.dtheta')}.</p>",
        "<h2>Loss distribution per epoch</h2>",
        f"<img id='distribution' alt='loss distribution per epoch' src='data:image/png;base64,{figure_distribution(tables)}'>",
        _table_html(summary),
        f"<h2>Persistent outliers (in the worst {k} of at least half the epochs)</h2>",
        f"<p>{len(persistent)} samples.</p>",
        _table_html(persistent.head(50)),
        "<h2>Loss against margin, visibility, V and distance (last epoch)</h2>",
        f"<img id='factors' alt='loss against factors' src='data:image/png;base64,{figure_factors(last, set(persistent.index))}'>",
        "<p>Spearman rank correlation with each loss term (negative for margin: samples near the "
        "switching ridge of the min lose more; negative for visibility: occluded targets lose more):</p>",
        _table_html(correlations(last)),
        f"<h2>The {len(worst_rows)} worst samples of epoch {last_epoch}</h2>",
    ]
    if strip_png:
        parts.append(f"<img id='strip' alt='worst samples' src='data:image/png;base64,{strip_png}'>")
    else:
        parts.append(
            "<p id='strip-missing'>The run's dataset is not on this machine (or is not a clfnet store): no image strip.</p>"
        )
    parts.append(_table_html(worst_rows.set_index("index")))
    parts.append("</body></html>")
    return "\n".join(parts), strip_png


def inspect_run(run_id: str, tracking_uri: str, out: str | Path, k: int = 20, log: bool = True) -> Path:
    """Write the report of ``run_id`` to ``out`` and (``log``) attach it to the run, where the
    MLflow UI shows it: ``report/per_sample_report.html`` and ``report/worst_samples.png``."""
    if not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", run_id):  # it names the default output file too
        raise ValueError(f"{run_id!r} is not an MLflow run id (letters, digits, - and _ only)")
    tables, params = load_tables(run_id, tracking_uri)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    text, strip_png = build_report(tables, params, run_id, k)
    out.write_text(text)
    if log:
        import mlflow

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "per_sample_report.html"
            path.write_bytes(out.read_bytes())
            client = mlflow.MlflowClient(tracking_uri)
            client.log_artifact(run_id, str(path), "report")
            if strip_png:
                png = Path(tmp) / "worst_samples.png"
                png.write_bytes(base64.b64decode(strip_png))
                client.log_artifact(run_id, str(png), "report")
    return out
