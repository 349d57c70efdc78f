"""The ``clfnet`` command line: argument parsing and printing only; every command fails with one
clear line and a non-zero exit. Each command lives in the module of its layer (``data``,
``train``, ``evaluate``, ``study``), registered by :func:`clfnet.cli.registry.command`."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
import warnings

from clfnet.cli.registry import COMMANDS

#: The modules whose commands ``clfnet --help`` lists, in the pipeline's order; importing one
#: registers its commands.
LAYERS = ("data", "train", "evaluate", "robustness", "study")
for _layer in LAYERS:
    importlib.import_module(f"clfnet.cli.{_layer}")


def build_parser() -> argparse.ArgumentParser:
    """Every registered command (see :func:`clfnet.cli.registry.command`) as a subcommand, in the order they are defined."""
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
