"""Benchmarks behind ``make bench-*``. Timings are best-of-N wall clock on this machine.

python -m clfnet.bench labels [--samples N]
"""

from __future__ import annotations

import argparse
import time

import torch


def best_of(fn, repeats: int = 5) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def bench_labels(samples: int) -> None:
    """cLf labels (V, dV, V_j, target, margin) for `samples` configurations and 3 cubes, one core."""
    from clfnet.kinematics import UR5_HOME
    from clfnet.lyapunov import cube_clf

    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(0)
    theta = torch.tensor(UR5_HOME, dtype=torch.float64) + torch.rand(
        samples, 6, generator=gen, dtype=torch.float64
    )
    pos = torch.rand(samples, 3, 3, generator=gen, dtype=torch.float64)
    quat = torch.randn(samples, 3, 4, generator=gen, dtype=torch.float64)
    cubes = torch.cat([pos, quat / quat.norm(dim=-1, keepdim=True)], -1)
    present = torch.rand(samples, 3, generator=gen) < 0.7
    present[:, 0] = True
    seconds = best_of(lambda: cube_clf(theta, cubes, present))
    print(
        f"labels: {samples} configurations x 3 cubes, float64, 1 thread: {seconds * 1000:.0f} ms "
        f"({samples / seconds / 1e6:.2f} M configurations/s)"
    )


def bench_data(samples: int, out_dir: str | None) -> None:
    """Stereo samples/s for 1 and 2 processes at the default resolution, split by stage."""
    import shutil
    import tempfile
    from pathlib import Path

    import numpy as np
    import zarr

    from clfnet.data.config import DatasetConfig
    from clfnet.data.generate import generate

    config = DatasetConfig(samples=samples, seed=0)
    cam = config.sim.camera
    root = Path(tempfile.mkdtemp(prefix="clfnet-bench-", dir=out_dir))
    rows = []
    try:
        for workers in (1, 2):
            path = root / f"w{workers}.zarr"
            start = time.perf_counter()
            t = generate(path, config, workers=workers, show_progress=False)
            wall = time.perf_counter() - start
            rows.append((workers, t, wall))
        print(
            f"data: {samples} stereo samples at {cam.width}x{cam.height}, TinyRenderer, blocks of {config.block}"
        )
        print(
            "| processes | samples/s (steady) | samples/s (with start-up) | render ms | sampling, IK, collision ms "
            "| labels, visibility ms | write ms | non-render / render |"
        )
        print("|---|---|---|---|---|---|---|---|")
        for workers, t, wall in rows:
            n = t.samples
            other = t.sample + t.labels + t.write
            print(
                f"| {workers} | {n / t.busy:.1f} | {n / wall:.1f} | {1000 * t.render / n:.1f} | {1000 * t.sample / n:.2f} "
                f"| {1000 * t.labels / n:.2f} | {1000 * t.write / n:.2f} | {100 * other / t.render:.1f}% |"
            )
        speedup = (rows[1][1].samples / rows[1][1].busy) / (rows[0][1].samples / rows[0][1].busy)
        print(f"2-process speed-up (steady): {speedup:.2f}x")
        path = root / "w1.zarr"
        files = sum(1 for p in path.rglob("*") if p.is_file())
        size = sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
        group = zarr.open_group(path, mode="r")
        rng = np.random.default_rng(0)
        order = rng.permutation(samples)[: min(samples, 200)]
        start = time.perf_counter()
        for i in order:
            for name in ("left", "right", "joints", "clf", "clf_grad"):
                group[name][int(i)]
        read = time.perf_counter() - start
        print(
            f"store: {files} files, {size / 2**20:.1f} MiB ({size / samples / 1024:.0f} KiB/sample); "
            f"random single-sample reads (left, right, joints, clf, clf_grad): {len(order) / read:.0f} samples/s"
        )
    finally:
        shutil.rmtree(root, ignore_errors=True)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m clfnet.bench")
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("labels")
    p.add_argument("--samples", type=int, default=100_000)
    p = sub.add_parser("data")
    p.add_argument("--samples", type=int, default=1024)
    p.add_argument("--dir", default=None, help="where the temporary stores go")
    args = parser.parse_args(argv)
    if args.what == "labels":
        bench_labels(args.samples)
    elif args.what == "data":
        bench_data(args.samples, args.dir)


if __name__ == "__main__":
    main()
