"""The registry of ``clfnet`` commands, and the options several of them share."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from clfnet.config import parse_overrides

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


def _train_config(args):
    from clfnet.lit.config import load_config

    config = load_config(args.config, parse_overrides(args.set))
    if getattr(args, "fresh", False):
        config.run.fresh = True
    return config


def _grasp_head_choices(args) -> dict:
    """The options of ``_grasp_head_options`` as ``clfnet.control.plan.learned_controllers``'
    keywords: each repeated value once, in order, the default where none is given."""

    def once(values, default):
        return list(dict.fromkeys(values or [default]))

    return {
        "calibrations": once(args.calibration, "config"),
        "geometries": once(args.geometry, "plane"),
        "yaws": once(args.yaw, "step"),
        "yaw_far_m": args.yaw_far,
        "presences": once(args.presence, "step"),
        "table_bias_m": None if args.table_bias is None else args.table_bias / 1000,
    }


def _grasp_head_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--calibration",
        action="append",
        choices=("config", "tool", "hand-eye", "hand-eye-twin", "hand-eye-focal"),  # plan.CALIBRATIONS
        help="the learned grasp head's cameras: as the scene config says (config, the default), "
        "corrected over each episode from where it sees the tool (tool), or once before each "
        "episode from the tool seen at 16 fixed arm poses (hand-eye), relative to the same "
        "calibration in the simulated twin of the calibrated cameras (hand-eye-twin: the head's "
        "own bias taken off), or with each camera's focal length fitted too (hand-eye-focal); all but config need a head trained with model.tool_keypoint; "
        "repeat to drive several on the same scenes",
    )
    p.add_argument(
        "--geometry",
        action="append",
        # clfnet.models.grasp.GEOMETRIES, spelled out: the command line does not import torch
        choices=("plane", "triangulated", "fitted", "per-cube"),
        help="where the learned grasp head's cubes are: its views' rays met with the table plane and "
        "corrected, as trained (plane, the default), the point where the two views' rays pass "
        "closest, no plane (triangulated: stereo's depth), or the plane's at the table height the "
        "pair measures over the episode (fitted), or at each cube's own where it stands off the "
        "table (per-cube); repeat to drive several on the same scenes",
    )
    p.add_argument(
        "--table-bias",
        type=float,
        metavar="MM",
        help="with --geometry fitted or per-cube: the head's own reading of a calibrated table, "
        "subtracted from every measured height (mm; clfnet depth prints it: the median over its "
        "validation split)",
    )
    p.add_argument(
        "--yaw",
        action="append",
        choices=("step", "far"),  # clfnet.control.plan.YAWS
        help="the learned grasp head's yaw of each cube: this step's estimate (step, the default) or "
        "the mean of its estimates while the tool was far from the cube (far: the yaw seen from afar, "
        "before the gripper enters the cube's glimpses); repeat to drive both on the same scenes",
    )
    p.add_argument(
        "--presence",
        action="append",
        choices=("step", "episode"),  # clfnet.control.plan.PRESENCES
        help="the learned grasp head's cubes on the table: by this step's presence logits (step, the "
        "default) or their mean over the episode so far (episode); repeat to drive both",
    )
    p.add_argument(
        "--yaw-far",
        type=float,
        metavar="M",
        help="with --yaw far: how far the tool must be from a cube for its yaw estimate to count (m, default 0.15)",
    )
