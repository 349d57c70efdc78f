"""``clfnet fit``, ``config`` and ``overfit``: training runs and their recipes."""

from __future__ import annotations

import argparse
import sys

from clfnet.cli.registry import _train_config, _train_config_options, command
from clfnet.config import parse_overrides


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


def export_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--checkpoint",
        required=True,
        help="a checkpoint, 'latest', a training config or models:/NAME/VERSION",
    )
    p.add_argument("--out", required=True, help="the MLflow model folder to write (must not exist)")
    p.add_argument("--tracking-uri", help="the registry of a models:/ checkpoint")


@command(
    "export",
    "write a checkpoint as an MLflow pyfunc model (mlflow.pyfunc.load_model, mlflow models serve)",
    export_arguments,
)
def cmd_export(args) -> int:
    from pathlib import Path

    from clfnet.control.controllers import LearnedController
    from clfnet.data.config import DatasetConfig
    from clfnet.export import save_pyfunc

    if Path(args.out).exists():
        raise ValueError(f"{args.out} exists: give a new folder for the model")
    controller = LearnedController.from_spec(args.checkpoint, args.tracking_uri)
    save_pyfunc(controller.module, controller.dataset or DatasetConfig(samples=1), args.out)
    print(f"wrote {args.out}: mlflow.pyfunc.load_model({str(args.out)!r}) loads it")
    return 0
