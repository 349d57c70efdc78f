"""The ``clfnet`` command line. Every command fails with one clear line and a non-zero exit."""

from __future__ import annotations

import argparse
import logging
import os
import re
import sys
import warnings
from collections.abc import Callable

from clfnet.config import load_yaml, merge, parse_overrides
from clfnet.servers import DEFAULT_ARTIFACTS, DEFAULT_PORT, DEFAULT_STORE

#: ``clfnet NAME``: (help, the function that declares its arguments, the function that runs it).
COMMANDS: dict[str, tuple[str, Callable, Callable]] = {}


def command(name: str, text: str, arguments: Callable[[argparse.ArgumentParser], None]):
    """Registers the decorated ``cmd_*`` function as ``clfnet NAME``; ``arguments`` declares its
    options, beside it, so that adding an option touches one place."""

    def register(run: Callable[[argparse.Namespace], int]):
        COMMANDS[name] = (text, arguments, run)
        return run

    return register


def _tracking_uri_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--tracking-uri", help="MLflow tracking URI (default $MLFLOW_TRACKING_URI or runs/mlflow.db)"
    )


def _train_config_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="YAML with data/model/loss/optim/trainer/run sections")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key (repeatable)")


def dataset_config(args) -> object:
    from clfnet.data.config import DatasetConfig

    data = load_yaml(args.config) if args.config else {}
    override: dict = {}
    if args.samples is not None:
        override["samples"] = args.samples
    if args.seed is not None:
        override["seed"] = args.seed
    camera = {k: v for k, v in (("width", args.width), ("height", args.height)) if v is not None}
    if camera:
        override["sim"] = {"camera": camera}
    if args.renderer:
        override = merge(override, {"sim": {"render": {"renderer": args.renderer}}})
    data = merge(data, override)
    if "samples" not in data:
        raise ValueError("--samples N is required (or 'samples' in the --config file)")
    return DatasetConfig.from_dict(data)


def generate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="dataset path (a zarr folder); resumed if it exists")
    p.add_argument("--samples", type=int, help="number of samples N")
    p.add_argument("--seed", type=int, help="dataset seed (default 0)")
    p.add_argument("--workers", type=int, default=1, help="processes on this machine")
    p.add_argument(
        "--shard", help="K/M: fill only blocks b with b %% M == K (one job of M on shared storage)"
    )
    p.add_argument("--config", help="YAML with DatasetConfig keys (sim, sampling, ...)")
    p.add_argument("--width", type=int, help="image width (px)")
    p.add_argument("--height", type=int, help="image height (px)")
    p.add_argument("--renderer", choices=("tiny", "egl"), help="pybullet renderer")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


@command("generate", "generate (or resume) a pybullet stereo dataset", generate_arguments)
def cmd_generate(args) -> int:
    from clfnet.data.generate import generate, parse_shard

    shard = parse_shard(args.shard)
    config = dataset_config(args)
    try:
        timing = generate(args.out, config, workers=args.workers, shard=shard, show_progress=not args.quiet)
    except KeyboardInterrupt:
        print(
            f"interrupted: finished samples are saved in {args.out}; run the same command to resume",
            file=sys.stderr,
        )
        return 130
    for damage in timing.lost:
        print(f"{args.out}: regenerated {damage}", file=sys.stderr)
    if timing.samples:
        print(f"generated {timing.samples} samples into {args.out}")
    else:
        print(f"{args.out}: nothing to do, every sample of this shard is done")
    return 0


def info_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path")


@command("info", "counts, completion and label statistics of a dataset", info_arguments)
def cmd_info(args) -> int:
    from clfnet.data.summary import summary

    print(summary(args.path))
    return 0


def show_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path")
    p.add_argument("--index", type=int, required=True)
    p.add_argument("--out", required=True)


@command("show", "render one sample's stereo pair with its labels to a PNG", show_arguments)
def cmd_show(args) -> int:
    from clfnet.data.summary import show

    show(args.path, args.index, args.out)
    print(f"wrote {args.out}")
    return 0


def verify_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path")
    p.add_argument("--full", action="store_true", help="also decode every block (reads the whole store)")
    p.add_argument("--repair", action="store_true", help="mark the damaged blocks unfinished for generate")


@command(
    "verify", "check that no chunk file of a finished block is lost (exit 1 if one is)", verify_arguments
)
def cmd_verify(args) -> int:
    from clfnet.data.store import mark_unfinished, open_store, verify

    group = open_store(args.path, mode="r+" if args.repair else "r", check_chunks=False)
    damage = verify(group, args.path, full=args.full)
    for d in damage:
        print(d)
    if damage:
        if args.repair:
            mark_unfinished(group, {d.block for d in damage})
        what = "marked unfinished" if args.repair else "damaged (--repair marks their blocks unfinished)"
        print(
            f"{args.path}: {len(damage)} chunk file(s) of finished blocks {what}; `clfnet generate` with "
            "the same settings regenerates the missing and the unfinished ones",
            file=sys.stderr,
        )
        return 1
    checked = "present and decodable" if args.full else "present (--full also decodes them)"
    print(f"{args.path}: every chunk file of the finished blocks is {checked}")
    return 0


def export_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path")
    p.add_argument("out")


@command("export-hdf5", "write a dataset to one HDF5 file", export_arguments)
def cmd_export(args) -> int:
    from clfnet.data.hdf5 import export_hdf5

    export_hdf5(args.path, args.out)
    print(f"wrote {args.out}")
    return 0


def import_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source")
    p.add_argument("out")


@command("import-hdf5", "rebuild a dataset from an HDF5 export", import_arguments)
def cmd_import(args) -> int:
    from clfnet.data.hdf5 import import_hdf5

    import_hdf5(args.source, args.out)
    print(f"wrote {args.out}")
    return 0


def _train_config(args):
    from clfnet.lit.config import load_config

    config = load_config(args.config, parse_overrides(args.set))
    if getattr(args, "fresh", False):
        config.run.fresh = True
    return config


def fit_arguments(p: argparse.ArgumentParser) -> None:
    _train_config_options(p)
    p.add_argument(
        "--fresh",
        action="store_true",
        help="a new run (MLflow run and checkpoint folder) even if this config's exists "
        "(run.fresh); the earlier ones are kept",
    )


@command(
    "fit", "train a cLf regressor (rerun: resumes an interrupted run, reports a finished one)", fit_arguments
)
def cmd_fit(args) -> int:
    from clfnet.lit.run import fit

    try:
        result = fit(_train_config(args))
    except (KeyboardInterrupt, SystemExit) as stop:  # Lightning ends a Ctrl-C'd fit with SystemExit(1)
        if isinstance(stop, SystemExit) and stop.code not in (1, None):
            raise
        print(
            "interrupted: where it stopped is saved in its last.ckpt; run the same command to resume",
            file=sys.stderr,
        )
        return 130
    if result.global_rank != 0:
        return 0
    if result.already_finished:
        figures = ", ".join(f"{k} {v:.4g}" for k, v in sorted(result.metrics.items()) if k.startswith("val/"))
        print(
            f"run {result.run_name} has finished ({result.epochs} epochs): nothing to train; "
            f"--fresh starts a new run beside it"
        )
        print(f"final validation: {figures or 'none logged'}")
    print(f"run {result.run_name}: MLflow run id {result.run_id}")
    print(f"checkpoints: best {result.best_checkpoint}, last {result.last_checkpoint}")
    print(f"tracking: {result.tracking_uri}  (open it with `make ui`: http://127.0.0.1:5000)")
    return 0


def config_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "action", choices=["show"], help="show: the resolved config and where each value came from"
    )
    p.add_argument("recipe", help="a training recipe (configs/*.yaml), with the base: chain it starts from")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key (repeatable)")


@command(
    "config",
    "print a recipe's resolved config, each value with the file (or default) it came from",
    config_arguments,
)
def cmd_config(args) -> int:
    from clfnet.lit.config import show_config

    print(show_config(args.recipe, parse_overrides(args.set)))
    return 0


def loss_curve(curve: list[float], points: int = 10) -> str:
    """The epoch training losses at about ``points`` evenly spaced epochs (the first and the last
    included), as three aligned rows: the epoch, its loss, and the fall from epoch 0's loss."""
    epochs = sorted({round(i * (len(curve) - 1) / max(points - 1, 1)) for i in range(points)})
    cells = [(str(e), f"{curve[e]:.3g}", f"{curve[0] / max(curve[e], 1e-30):.0f}x") for e in epochs]
    width = max(len(c) for cell in cells for c in cell)
    rows = [("epoch", 0), ("loss", 1), ("fall", 2)]
    return "\n".join(f"{label:>6} " + " ".join(cell[i].rjust(width) for cell in cells) for label, i in rows)


@command(
    "overfit",
    "sanity run, a new one each time: the training loss on a small set must fall 100-fold",
    _train_config_options,
)
def cmd_overfit(args) -> int:
    from clfnet.lit.config import OverfitConfig
    from clfnet.lit.run import fit

    config = _train_config(args)
    if config.overfit is None:
        config.overfit = OverfitConfig()
    config.run.fresh = True  # a check: every invocation trains from scratch and passes on its own figures
    result = fit(config)
    if result.global_rank != 0:
        return 0
    curve = result.curve or []
    if not curve:
        raise RuntimeError("the overfit run logged no training loss")
    drop = curve[0] / max(curve[-1], 1e-30)
    print(loss_curve(curve))
    print(
        f"overfit {config.data.mode}: training loss {curve[0]:.4g} (epoch 0) -> {curve[-1]:.4g} "
        f"(epoch {len(curve) - 1}), {drop:.0f}-fold; run id {result.run_id}"
    )
    if drop < config.overfit.factor:
        print(
            f"overfit FAILED: the loss fell {drop:.1f}-fold, less than {config.overfit.factor:g}-fold",
            file=sys.stderr,
        )
        return 1
    return 0


def evaluate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--controller",
        action="append",
        choices=("oracle", "learned", "teacher"),
        help="repeat to compare several on the same scenes (default oracle); teacher: the "
        "oracle drives and the checkpoint only predicts (shadow diagnostics)",
    )
    p.add_argument(
        "--checkpoint",
        action="append",
        help="a training checkpoint, 'latest' (under runs/checkpoints), a training config "
        "(its run's last checkpoint) or a registered model (models:/NAME/VERSION, models:/NAME@ALIAS); "
        "repeat to evaluate several",
    )
    p.add_argument(
        "--alias",
        help="point this alias of the registered model at the evaluated version; 'champion' only if "
        "its reach on these scenes beats the current champion's",
    )
    p.add_argument("--mode", choices=("stereo", "mono"), help="refuse a checkpoint of the other mode")
    p.add_argument(
        "--fusion",
        action="append",
        choices=("none", "mean"),
        help="the grasp head's cube estimates: this step's (none, the default) or fused over the "
        "episode (mean); repeat to evaluate both on the same scenes",
    )
    p.add_argument(
        "--fusion-gate",
        type=float,
        help="m (default 0.03): a cube estimate further than this from the fused one is held out; three in a row "
        "mean the cube moved and its fusion starts afresh",
    )
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenes", choices=("train", "heldout"), default="heldout")
    p.add_argument("--dataset", help="take the scene (cameras, workspace, gripper) from this dataset")
    p.add_argument("--device", default="cpu", help="torch device of the learned controller")
    p.add_argument("--record", type=int, default=3, help="GIFs of the first N episodes")
    p.add_argument(
        "--workers", type=int, default=1, help="processes running episodes side by side (one per core)"
    )
    p.add_argument("--out", help="output folder (default runs/evaluate/<scenes>-seed<S>)")
    _tracking_uri_option(p)
    p.add_argument("--no-mlflow", action="store_true", help="write the files only")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="episode setting, for example time_limit=5 (repeatable)",
    )


@command("evaluate", "closed-loop reaching and grasping episodes in pybullet", evaluate_arguments)
def cmd_evaluate(args) -> int:
    from pathlib import Path

    from clfnet.config import build
    from clfnet.control import plan
    from clfnet.control.controllers import FusionConfig, LearnedController
    from clfnet.control.episode import EpisodeConfig
    from clfnet.control.report import evaluate_table, paired_lines
    from clfnet.control.runner import Evaluation
    from clfnet.tracking import resolve_tracking_uri

    names = args.controller or ["oracle"]
    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    fusion = FusionConfig() if args.fusion_gate is None else FusionConfig(gate_m=args.fusion_gate)
    fusion.check()
    fusions = [fusion if f == "mean" else None for f in dict.fromkeys(args.fusion or ["none"])]
    if args.alias is not None and (args.no_mlflow or not re.fullmatch(r"[\w-]+", args.alias)):
        raise ValueError(f"--alias {args.alias!r} needs a name of letters, digits, - or _, and MLflow")
    learned = []
    if "learned" in names or "teacher" in names:
        if not args.checkpoint:
            raise ValueError(
                "--controller learned/teacher needs --checkpoint PATH (or 'latest', a training config or models:/...)"
            )
        learned = plan.learned_controllers(
            args.checkpoint, fusions, args.tracking_uri, args.device, args.mode
        )
    elif args.alias is not None:
        raise ValueError(
            "--alias names a registered model's version: give --controller learned and --checkpoint"
        )
    dataset = plan.evaluation_scene(learned, args.dataset)
    episode = build(EpisodeConfig, parse_overrides(args.set), where="episode")
    root = Path(args.out or f"runs/evaluate/{args.scenes}-seed{args.seed}")
    uri = None if args.no_mlflow else resolve_tracking_uri(args.tracking_uri)
    controllers = plan.drives(names, learned, dataset)
    versions = {  # --alias: the registered versions of the learned controllers, found before any episode
        id(c): plan.registered_version(c, uri)
        for c, _ in controllers
        if args.alias is not None and isinstance(c, LearnedController) and c.fusion is None
    }
    results = []
    for controller, tag in controllers:
        evaluation = Evaluation(
            dataset,
            args.episodes,
            plan.output_folder(root, controller, tag, dataset, args.episodes),
            seed=args.seed,
            scenes=args.scenes,
            config=episode,
            record=args.record,
            progress=not args.quiet,
            workers=args.workers,
        )
        result = evaluation.run(controller)
        results.append(result)
        _report_evaluation(controller, result, uri, args.alias, versions.get(id(controller)))
    print(evaluate_table([r.summary for r in results]))
    if len(results) > 1:  # the same scenes for every controller: compare them episode by episode
        for line in paired_lines([r.summary["controller"] for r in results], [r.rows for r in results]):
            print(line)
    return 0


def _report_evaluation(controller, result, uri: str | None, alias: str | None, version) -> None:
    """An evaluation's MLflow run (where MLflow is on), its folder, and the alias it moves."""
    from clfnet.control.tracking import log_to_mlflow
    from clfnet.lineage import scenes_dataset, set_alias

    summary, where = result.summary, ""
    if uri is not None:
        summary["mlflow_run_id"], logged = log_to_mlflow(
            summary, result.out_dir, uri, controller.training_run_id, result.rows, controller.model_version
        )
        where = f", MLflow run {summary['mlflow_run_id']}" + ("" if logged else " (logged before)")
    print(f"{controller.name}: {result.out_dir}/summary.json{where}")
    if version is not None:
        print(set_alias(uri, version, alias, summary["reach_rate"], scenes_dataset(summary).digest))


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
    summary = sweep(config, args.workers, args.storage, args.study, args.tracking_uri)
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


def build_parser() -> argparse.ArgumentParser:
    """Every registered command (see :func:`command`) as a subcommand, in the order they are defined."""
    parser = argparse.ArgumentParser(prog="clfnet", description="stereo cLf learning for UR5 reaching")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (text, arguments, run) in COMMANDS.items():
        p = sub.add_parser(name, help=text)
        arguments(p)
        p.set_defaults(func=run)
    return parser


def quiet_libraries() -> None:
    """Keep the terminal to clfnet's progress and results: Lightning's notices (the devices it
    found, its litlogger tip, why it stopped), MLflow's database set-up, and two warnings that say
    nothing about the run (a run folder holds ``run.json`` before its first checkpoint; Lightning's
    own use of a torch API that torch deprecated)."""
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # the report's downloads
    logging.getLogger("lightning.pytorch.utilities.rank_zero").setLevel(logging.WARNING)
    logging.getLogger("mlflow.store.db.utils").setLevel(logging.WARNING)
    # A chunk that fails to decode aborts zarr's other reads of the call: at exit asyncio reports
    # each as a pending task destroyed, after the command has said what failed in its one line.
    logging.getLogger("asyncio").setLevel(logging.CRITICAL)
    warnings.filterwarnings("ignore", message=r"coroutine .* was never awaited")
    warnings.filterwarnings("ignore", message=r"Checkpoint directory .* exists and is not empty")
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)` is deprecated")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    quiet_libraries()
    try:
        return args.func(args)
    except KeyboardInterrupt:  # what is finished is kept by every command: the rerun resumes
        print(f"clfnet {args.command}: interrupted; run the same command to resume", file=sys.stderr)
        return 130
    except (ValueError, RuntimeError, OSError) as err:  # OSError: a full disk, a lost mount, a permission
        message = " / ".join(line.strip() for line in str(err).splitlines() if line.strip())  # one line
        print(f"clfnet {args.command}: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
