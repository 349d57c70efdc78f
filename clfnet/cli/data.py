"""``clfnet generate``, ``info``, ``show``, ``verify``, ``export-hdf5``, ``import-hdf5``: the dataset."""

from __future__ import annotations

import argparse
import sys

from clfnet.cli.registry import command
from clfnet.config import load_yaml, merge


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
