"""``clfnet evaluate``: controllers in closed-loop episodes, side by side."""

from __future__ import annotations

import argparse
import re

from clfnet.cli.registry import _grasp_head_choices, _grasp_head_options, _tracking_uri_option, command
from clfnet.config import parse_overrides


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
    _learned_arguments(p)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenes", choices=("train", "heldout"), default="heldout")
    p.add_argument("--dataset", help="take the scene (cameras, workspace, gripper) from this dataset")
    p.add_argument("--record", type=int, default=3, help="GIFs of the first N episodes")
    p.add_argument(
        "--workers", type=int, default=1, help="processes running episodes side by side (one per core)"
    )
    p.add_argument(
        "--lockstep",
        type=int,
        metavar="K",
        help="episodes each worker steps together, one batched network call per step (default: "
        "clfnet.control.runner.Evaluation's, chosen by measurement); 1 runs them one at a time",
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


def _learned_arguments(p: argparse.ArgumentParser) -> None:
    """How the learned controllers run: their mode, the fusion of cube estimates, the runtime."""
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
    _grasp_head_options(p)
    p.add_argument("--device", default="cpu", help="torch device of the learned controller")
    p.add_argument(
        "--runtime",
        choices=("eager", "onnxruntime"),
        default="eager",
        help="the learned controller's network in eager PyTorch (the reference) or exported to ONNX "
        "Runtime (CPU; the exact cLf stays in PyTorch)",
    )


@command("evaluate", "closed-loop reaching and grasping episodes in pybullet", evaluate_arguments)
def cmd_evaluate(args) -> int:
    from pathlib import Path

    from clfnet.config import build
    from clfnet.control import plan
    from clfnet.control.controllers import LearnedController
    from clfnet.control.episode import EpisodeConfig
    from clfnet.control.report import evaluate_table, paired_lines
    from clfnet.control.runner import Evaluation
    from clfnet.tracking import resolve_tracking_uri

    names = args.controller or ["oracle"]
    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    if args.alias is not None and (args.no_mlflow or not re.fullmatch(r"[\w-]+", args.alias)):
        raise ValueError(f"--alias {args.alias!r} needs a name of letters, digits, - or _, and MLflow")
    learned = _learned(args, names)
    dataset = plan.evaluation_scene(learned, args.dataset)
    episode = build(EpisodeConfig, parse_overrides(args.set), where="episode")
    root = Path(args.out or f"runs/evaluate/{args.scenes}-seed{args.seed}")
    uri = None if args.no_mlflow else resolve_tracking_uri(args.tracking_uri)
    controllers = plan.drives(names, learned, dataset)
    versions = {  # --alias: the registered versions of the learned controllers, found before any episode
        id(c): plan.registered_version(c, uri)
        for c, _ in controllers
        if args.alias is not None and isinstance(c, LearnedController) and c.fusion is c.yaw_hold is None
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
            **({} if args.lockstep is None else {"lockstep": args.lockstep}),
        )
        result = evaluation.run(controller)
        results.append(result)
        _report_evaluation(controller, result, uri, args.alias, versions.get(id(controller)))
    print(evaluate_table([r.summary for r in results]))
    if len(results) > 1:  # the same scenes for every controller: compare them episode by episode
        for line in paired_lines([r.summary["controller"] for r in results], [r.rows for r in results]):
            print(line)
    return 0


def _learned(args, names: list[str]) -> list:
    """The learned controllers ``--checkpoint`` names, once per ``--fusion``; none without
    ``--controller learned`` or ``teacher``."""
    from clfnet.control import plan
    from clfnet.control.fusion import FusionConfig

    fusion = FusionConfig() if args.fusion_gate is None else FusionConfig(gate_m=args.fusion_gate)
    fusion.check()
    fusions = [fusion if f == "mean" else None for f in dict.fromkeys(args.fusion or ["none"])]
    if "learned" not in names and "teacher" not in names:
        if args.alias is not None:
            raise ValueError(
                "--alias names a registered model's version: give --controller learned and --checkpoint"
            )
        return []
    if not args.checkpoint:
        raise ValueError(
            "--controller learned/teacher needs --checkpoint PATH (or 'latest', a training config or models:/...)"
        )
    return plan.learned_controllers(
        args.checkpoint,
        fusions,
        args.tracking_uri,
        args.device,
        args.mode,
        args.runtime,
        **_grasp_head_choices(args),
    )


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
