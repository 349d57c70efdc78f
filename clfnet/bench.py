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


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m clfnet.bench")
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("labels")
    p.add_argument("--samples", type=int, default=100_000)
    args = parser.parse_args(argv)
    if args.what == "labels":
        bench_labels(args.samples)


if __name__ == "__main__":
    main()
