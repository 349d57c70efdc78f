"""The ``clfnet`` command line. Every command fails with one clear line and a non-zero exit."""

from __future__ import annotations

import argparse
import sys


def dataset_config(args) -> object:
    from clfnet.data.config import DatasetConfig, load_yaml, merge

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
    if timing.samples:
        print(f"generated {timing.samples} samples into {args.out}")
    else:
        print(f"{args.out}: nothing to do, every sample of this shard is done")
    return 0


def cmd_info(args) -> int:
    from clfnet.data.inspect import summary

    print(summary(args.path))
    return 0


def cmd_show(args) -> int:
    from clfnet.data.inspect import show

    show(args.path, args.index, args.out)
    print(f"wrote {args.out}")
    return 0


def cmd_export(args) -> int:
    from clfnet.data.inspect import export_hdf5

    export_hdf5(args.path, args.out)
    print(f"wrote {args.out}")
    return 0


def cmd_import(args) -> int:
    from clfnet.data.inspect import import_hdf5

    import_hdf5(args.source, args.out)
    print(f"wrote {args.out}")
    return 0


def parse_overrides(items: list[str] | None) -> dict:
    """``["trainer.max_epochs=3", "data.path=x.zarr"]`` -> nested dict (values parsed as YAML)."""
    import yaml

    out: dict = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set takes key=value (for example trainer.max_epochs=3), got {item!r}")
        node = out
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = yaml.safe_load(value)
    return out


def _train_config(args):
    from clfnet.lit.run import load_config

    return load_config(args.config, parse_overrides(args.set))


def cmd_fit(args) -> int:
    from clfnet.lit.run import fit

    result = fit(_train_config(args))
    if result.global_rank != 0:
        return 0
    print(f"run {result.run_name}: MLflow run id {result.run_id}")
    print(f"checkpoints: best {result.best_checkpoint}, last {result.last_checkpoint}")
    print(f"tracking: {result.tracking_uri}  (open it with `make ui`: http://127.0.0.1:5000)")
    return 0


def cmd_overfit(args) -> int:
    from clfnet.lit.run import OverfitConfig, fit

    config = _train_config(args)
    if config.overfit is None:
        config.overfit = OverfitConfig()
    result = fit(config)
    if result.global_rank != 0:
        return 0
    curve = result.curve or []
    if not curve:
        raise RuntimeError("the overfit run logged no training loss")
    drop = curve[0] / max(curve[-1], 1e-30)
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="clfnet", description="stereo cLf learning for UR5 reaching")
    sub = parser.add_subparsers(dest="command", required=True)

    g = sub.add_parser("generate", help="generate (or resume) a pybullet stereo dataset")
    g.add_argument("--out", required=True, help="dataset path (a zarr folder); resumed if it exists")
    g.add_argument("--samples", type=int, help="number of samples N")
    g.add_argument("--seed", type=int, help="dataset seed (default 0)")
    g.add_argument("--workers", type=int, default=1, help="processes on this machine")
    g.add_argument(
        "--shard", help="K/M: fill only blocks b with b %% M == K (one job of M on shared storage)"
    )
    g.add_argument("--config", help="YAML with DatasetConfig keys (sim, sampling, ...)")
    g.add_argument("--width", type=int, help="image width (px)")
    g.add_argument("--height", type=int, help="image height (px)")
    g.add_argument("--renderer", choices=("tiny", "egl"), help="pybullet renderer")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.set_defaults(func=cmd_generate)

    i = sub.add_parser("info", help="counts, completion and label statistics of a dataset")
    i.add_argument("path")
    i.set_defaults(func=cmd_info)

    s = sub.add_parser("show", help="render one sample's stereo pair with its labels to a PNG")
    s.add_argument("path")
    s.add_argument("--index", type=int, required=True)
    s.add_argument("--out", required=True)
    s.set_defaults(func=cmd_show)

    e = sub.add_parser("export-hdf5", help="write a dataset to one HDF5 file")
    e.add_argument("path")
    e.add_argument("out")
    e.set_defaults(func=cmd_export)

    for name, func, text in (
        ("fit", cmd_fit, "train a cLf regressor (resumes the same run when rerun)"),
        ("overfit", cmd_overfit, "sanity run: the training loss on a small set must fall 100-fold"),
    ):
        f = sub.add_parser(name, help=text)
        f.add_argument("--config", help="YAML with data/model/loss/optim/trainer/run sections")
        f.add_argument(
            "--set", action="append", metavar="KEY=VALUE", help="override a config key (repeatable)"
        )
        f.set_defaults(func=func)

    m = sub.add_parser("import-hdf5", help="rebuild a dataset from an HDF5 export")
    m.add_argument("source")
    m.add_argument("out")
    m.set_defaults(func=cmd_import)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, RuntimeError, FileNotFoundError) as err:
        print(f"clfnet {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
