"""``clfnet robustness``: controllers in a lab unlike its config (issue 35), factor by factor."""

from __future__ import annotations

import argparse

from clfnet.cli.registry import _grasp_head_choices, _grasp_head_options, _tracking_uri_option, command
from clfnet.config import parse_overrides


def robustness_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--list", action="store_true", help="print each factor, its unit and default severities")
    p.add_argument(
        "--controller",
        action="append",
        choices=("oracle", "learned", "open-loop"),
        help="repeat to drive several on the same scenes (default oracle); open-loop: the checkpoint's "
        "estimate of the cubes from its first frame, then the exact cLf servo to it, blind",
    )
    p.add_argument(
        "--checkpoint",
        action="append",
        help="as clfnet evaluate's (a checkpoint, 'latest', a training config or models:/...); repeatable",
    )
    p.add_argument(
        "--factor",
        action="append",
        metavar="NAME[=S1,S2,...]",
        help="a factor at its default severities, or at these; repeatable (default: every factor); "
        "'nominal' alone drives only the nominal world",
    )
    p.add_argument(
        "--push-at",
        type=float,
        default=0.5,
        help="a push comes when the tool has covered this fraction of its starting distance to the target",
    )
    _grasp_head_options(p)
    p.add_argument("--open-loop-frames", type=int, default=1, help="frames the open-loop controller looks at")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenes", choices=("train", "heldout"), default="heldout")
    p.add_argument("--dataset", help="take the scene (cameras, workspace, gripper) from this dataset")
    p.add_argument("--workers", type=int, default=1, help="processes running episodes side by side")
    p.add_argument("--lockstep", type=int, default=1, help="episodes each worker steps together")
    p.add_argument(
        "--runtime", choices=("eager", "onnxruntime"), default="eager", help="the learned network's"
    )
    p.add_argument("--out", default="runs/robustness", help="output folder (rerun to resume)")
    _tracking_uri_option(p)
    p.add_argument("--no-mlflow", action="store_true", help="write the files only")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="episode setting (repeatable)")


@command(
    "robustness",
    "controllers at nominal and under each perturbation of the lab, on the same scenes (make robustness)",
    robustness_arguments,
)
def cmd_robustness(args) -> int:
    from pathlib import Path

    from clfnet import robustness
    from clfnet.config import build
    from clfnet.control import plan
    from clfnet.control.episode import EpisodeConfig
    from clfnet.control.open_loop import OpenLoopController
    from clfnet.tracking import resolve_tracking_uri

    if args.list:
        print(robustness.factor_list())
        return 0
    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    perturbations = robustness.parse_factors(args.factor, args.push_at)
    names = args.controller or ["oracle"]
    if ("learned" in names or "open-loop" in names) and not args.checkpoint:
        raise ValueError(
            "--controller learned/open-loop needs --checkpoint PATH (or 'latest', a config, models:/...)"
        )
    learned = (
        plan.learned_controllers(
            args.checkpoint,
            [None],
            args.tracking_uri,
            "cpu",
            None,
            args.runtime,
            **_grasp_head_choices(args),
        )
        if args.checkpoint
        else []
    )
    dataset = plan.evaluation_scene(learned, args.dataset)
    controllers = plan.drives([n for n in names if n != "open-loop"], learned, dataset)
    controllers = [c for c, _ in controllers]
    if "open-loop" in names:
        controllers += [OpenLoopController(model, args.open_loop_frames) for model in learned]
    suite = robustness.Suite(
        controllers,
        perturbations,
        dataset,
        args.episodes,
        Path(args.out),
        seed=args.seed,
        scenes=args.scenes,
        config=build(EpisodeConfig, parse_overrides(args.set), where="episode"),
        workers=args.workers,
        lockstep=args.lockstep,
        progress=not args.quiet,
    )
    suite.check()
    print(suite.estimate(), flush=True)
    suite.run(None if args.no_mlflow else resolve_tracking_uri(args.tracking_uri))
    print((Path(args.out) / "report.md").read_text())
    return 0
