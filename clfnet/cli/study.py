"""``clfnet sweep``, ``inspect``, ``compare`` and ``server``: studies, reports and servers."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from clfnet.cli.registry import _tracking_uri_option, _train_config, _train_config_options, command
from clfnet.config import parse_overrides
from clfnet.servers import DEFAULT_ARTIFACTS, DEFAULT_PORT, DEFAULT_STORE


def sweep_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="sweeps/default.yaml", help="sweep file (see sweeps/default.yaml)")
    p.add_argument("--trials", type=int, help="the study's trial budget (rerun to resume up to it)")
    p.add_argument("--workers", type=int, default=1, help="worker processes on this machine")
    p.add_argument("--storage", help="journal file path (default runs/optuna/journal.log) or an RDB URL")
    p.add_argument("--study", help="study name (default: the sweep file's)")
    _tracking_uri_option(p)
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a sweep-file key")
    p.add_argument(
        "--closed-loop",
        type=int,
        metavar="EPISODES",
        help="then drive every finished trial's model in EPISODES held-out scenes and rank each "
        "validation metric against its reach and grasp (Spearman), in the report",
    )
    p.add_argument(
        "--closed-loop-seed",
        type=int,
        default=2,
        help="the held-out scenes' seed for --closed-loop (default 2: not the reports' seeds 0 and 1)",
    )


@command("sweep", "Optuna search over loss weights, dtheta and learning rate", sweep_arguments)
def cmd_sweep(args) -> int:
    from clfnet.sweep import load_sweep, sweep

    overrides = parse_overrides(args.set)
    if args.trials is not None:
        overrides["trials"] = args.trials
    config = load_sweep(args.config, overrides)
    if args.closed_loop is not None and args.closed_loop < 1:
        raise ValueError(f"--closed-loop takes the episodes per trial, at least 1, got {args.closed_loop}")
    summary = sweep(
        config,
        args.workers,
        args.storage,
        args.study,
        args.tracking_uri,
        say=lambda line: print(line, flush=True),
    )
    if args.closed_loop:
        from clfnet.sweep import closed_loop
        from clfnet.sweep.closed_loop import best_predictor

        summary = closed_loop(
            config,
            args.closed_loop,
            args.closed_loop_seed,
            args.workers,
            args.storage,
            args.study,
            args.tracking_uri,
        )
        for row in summary["closed_loop"]:
            print(
                f"  {row['metric']:<22} rho with reach {row['reach_rate_rho']:+.2f} (p {row['reach_rate_p']:.2g}), "
                f"with grasp {row['grasp_rate_rho']:+.2f} (p {row['grasp_rate_p']:.2g}), {row['n']} trials"
            )
        best = best_predictor(summary["closed_loop"])
        print(f"best predictor of reach: {best['metric'] if best else 'none'}")
    print(f"study {summary['study']} ({summary['storage']}): trials {summary['trials']}")
    if "best_value" not in summary:
        print("no trial completed: see the failed trials' runs in MLflow", file=sys.stderr)
        return 1
    print(
        f"best {summary['objective']} = {summary['best_value']:.4g} (trial {summary['best_trial']}, "
        f"MLflow run {summary['best_mlflow_run_id']})"
    )
    if "baseline_value" in summary:
        print(
            f"baseline (the base config's values, trial {summary['baseline_trial']}) = {summary['baseline_value']:.4g}"
        )
    print(f"best params: {summary['best_params']}")
    for name, value in summary["importance"].items():
        print(f"  importance {name}: {value:.3f}")
    print(
        f"parent MLflow run {summary['mlflow_parent_run_id']}: best_params.json, importance.md, history.png"
    )
    return 0


def inspect_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_id")
    p.add_argument("--out", help="HTML file (default runs/reports/RUN_ID.html)")
    p.add_argument("--top-k", type=int, default=20, help="worst samples per epoch that count as outliers")
    _tracking_uri_option(p)
    p.add_argument("--no-log", action="store_true", help="do not attach the report to the run")


@command("inspect", "HTML report of a training run's per-sample validation losses", inspect_arguments)
def cmd_inspect(args) -> int:
    from mlflow import MlflowClient

    from clfnet.lineage import run_datasets
    from clfnet.report import inspect_run
    from clfnet.tracking import resolve_tracking_uri

    out = args.out or f"runs/reports/{args.run_id}.html"
    uri = resolve_tracking_uri(args.tracking_uri)
    path = inspect_run(args.run_id, uri, out, args.top_k, log=not args.no_log)
    print(
        f"wrote {path}"
        + ("" if args.no_log else f" (and report/per_sample_report.html in run {args.run_id})")
    )
    for context, name, digest, source in run_datasets(MlflowClient(uri), args.run_id):
        print(f"{context} data: {name}, digest {digest}, {source}")
    return 0


def depth_arguments(p: argparse.ArgumentParser) -> None:
    _train_config_options(p)
    p.add_argument("--checkpoint", help="the weights (default: the last checkpoint of the config's run)")
    p.add_argument("--out", help="also write every validation cube's errors to this CSV file")


@command(
    "depth",
    "the grasp head's validation errors along and across each cube's line of sight, by distance: "
    "the table plane's point against the pair's keypoints triangulated",
    depth_arguments,
)
def cmd_depth(args) -> int:
    import numpy as np

    from clfnet.lit.checkpoints import LAST, resolve_checkpoint, run_checkpoint_dir
    from clfnet.viewbins import depth_table, table_heights, validation_tables

    if args.config is None:
        raise ValueError("--config: the training config whose validation split (and run) to read")
    config = _train_config(args)
    checkpoint = resolve_checkpoint(args.checkpoint) if args.checkpoint else run_checkpoint_dir(config) / LAST
    if not Path(checkpoint).is_file():
        raise ValueError(f"{checkpoint}: no checkpoint; train it first (clfnet fit --config {args.config})")
    if args.out:  # its folder made before the pass, not found missing after it
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    tables = validation_tables(config, str(checkpoint))  # one pass over the split
    errors = tables["cubes"]
    if args.out:
        errors.to_csv(args.out, index=False)
    rows = depth_table(errors)
    geometries = [k.removesuffix("_along_mm") for k in rows[0] if k.endswith("_along_mm")]
    print(
        f"{checkpoint}: {len(errors)} present cubes of the validation split; mm, mean |along| / mean across"
    )
    print(
        "| distance, or seen by the worse view | cubes | "
        + " | ".join(f"{g}: along / across" for g in geometries)
        + " |"
    )
    print("|---|---|" + "---|" * len(geometries))
    for r in rows:
        low, high = r["distance_m"]
        cells = [f"{r['bin']} ({low:.2f}-{high:.2f} m)", str(r["cubes"])]
        cells += [f"{r[f'{g}_along_mm']:.1f} / {r[f'{g}_across_mm']:.1f}" for g in geometries]
        print("| " + " | ".join(cells) + " |")
    if "triangulated_height_m" in errors:
        from clfnet.control.table import TABLE_TOLERANCE_M

        h = 1000 * table_heights(errors)
        print(
            f"the table's height from one image's triangulated cubes (median over each of {len(h)} "
            f"samples' cubes), mm above the true: median {np.median(h):+.1f} (its --table-bias), mean "
            f"{h.mean():+.1f}, sd {h.std():.1f}, 95% within {np.quantile(np.abs(h), 0.95):.1f} "
            f"(--geometry fitted keeps the config's table within {1000 * TABLE_TOLERANCE_M:.0f})"
        )
    if "tool" in tables:
        tool = tables["tool"]
        angle = np.linalg.norm(tool[[f"rotation_{a}_deg" for a in "xyz"]].to_numpy(), axis=1)
        common = [
            np.linalg.norm(part[[f"rotation_{a}_deg" for a in "xyz"]].mean().to_numpy())
            for _, part in tool.groupby("view")
        ]
        print(
            f"the tool keypoint in {len(tool)} views that see it: refined {tool.refined_px.mean():.2f} px "
            f"(median {tool.refined_px.median():.2f}, 90% within {tool.refined_px.quantile(0.9):.2f}), "
            f"raw {tool.raw_px.mean():.2f}; the rotation one view's tool gives (--calibration tool; "
            f"0 is right): {angle.mean():.2f} deg on average, its mean over the split "
            + " / ".join(f"{c:.2f}" for c in common)
            + " deg per view"
        )
    return 0


def compare_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        required=True,
        action="append",
        help="one training config (its stereo against its mono model), or two (A against B, "
        "differing only in the --vary keys), on the same scenes",
    )
    p.add_argument(
        "--vary",
        type=lambda text: [k for k in text.split(",") if k],
        metavar="KEY[,KEY]",
        help="with two configs: the keys (dotted, or a section such as model) they may differ in",
    )
    p.add_argument("--seeds", type=int, default=3, help="training seeds per variant")
    p.add_argument("--episodes", type=int, default=100, help="held-out closed-loop episodes per model")
    p.add_argument("--out", default="runs/compare", help="report folder (rerun to resume)")
    p.add_argument("--workers", type=int, default=1, help="processes running the episodes side by side")
    _tracking_uri_option(p)
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="training config override")
    p.add_argument("--episode-set", action="append", metavar="KEY=VALUE", help="episode setting")


@command(
    "compare",
    "train two variants (stereo and mono, or two configs) alike, drive the same scenes, compare them pairwise",
    compare_arguments,
)
def cmd_compare(args) -> int:
    from clfnet.compare import compare, paired_markdown

    result = compare(
        args.config,
        args.seeds,
        args.episodes,
        parse_overrides(args.set),
        parse_overrides(args.episode_set),
        args.out,
        args.tracking_uri,
        args.workers,
        vary=args.vary,
    )
    print(result["report"])
    print(f"wrote {result['path']}; MLflow parent run {result['mlflow_parent_run_id']}")
    if result["paired"]:  # the table and the answer last, where a reader looks
        print("\n".join(paired_markdown(result["paired"])))
    return 0


def server_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--store", help=f"database URL (default $CLFNET_DB_URL, else sqlite:///{DEFAULT_STORE})")
    p.add_argument("--artifacts", default=DEFAULT_ARTIFACTS, help="folder the server keeps artifacts in")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default: this machine only)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT)
    p.add_argument("--workers", type=int, default=2, help="server worker processes")
    p.add_argument(
        "--allowed-host",
        action="append",
        metavar="NAME",
        help="another name clients reach the server by (repeatable; this machine's name is allowed)",
    )


@command("server", "an MLflow tracking server for several machines (make server)", server_arguments)
def cmd_server(args) -> int:
    from clfnet.servers import serve

    serve(
        args.store, args.artifacts, args.host, args.port, args.workers, args.allowed_host or []
    )  # becomes mlflow server
    return 0
