"""Benchmarks behind ``make bench-*``. Timings are best-of-N wall clock on this machine.

python -m clfnet.bench labels|data|train|control|inference|render|loop [options]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from clfnet.bench_loop import bench_inference, bench_loop, bench_render, best_of
from clfnet.sim.scene import views_of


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
            "| visibility ms | labels ms | write ms | non-render / render |"
        )
        print("|---|---|---|---|---|---|---|---|---|")
        for workers, t, wall in rows:
            n = t.samples
            other = t.sample + t.visibility + t.labels + t.write
            print(
                f"| {workers} | {n / t.busy:.1f} | {n / wall:.1f} | {1000 * t.render / n:.1f} | {1000 * t.sample / n:.2f} "
                f"| {1000 * t.visibility / n:.2f} | {1000 * t.labels / n:.2f} | {1000 * t.write / n:.2f} "
                f"| {100 * other / t.render:.1f}% |"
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


def _thesis_regressor(mode: str, naive: bool):
    """The thesis regressor as trained (one backbone pass per sample, shared by its 7 Siamese rows)
    or, with ``naive``, what SPEC §6 forbids, for comparison: the backbone once per descriptor row."""
    from clfnet.models.config import ModelConfig
    from clfnet.models.regressor import ClfRegressor

    class NaiveSiamese(ClfRegressor):
        def forward(self, images, descriptors):
            outs = []
            for r in range(descriptors.shape[1]):
                feats = self.features(images)
                outs.append(self.head(torch.cat([feats, descriptors[:, r]], -1)))
            return torch.stack(outs, 1)

    config = ModelConfig(head="thesis", pool="avg", refine=False, init="none")
    return (NaiveSiamese if naive else ClfRegressor)(config, mode, "images", True)


def _train_rate(model, views: int, steps: int, batch: int, device: str, gen) -> float:
    """Training samples/s of ``model`` on random 224x224 images and descriptors."""
    from clfnet.kinematics import siamese_descriptors
    from clfnet.lit.loss import clf_loss

    model.to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    images = torch.randn(batch, views, 3, 224, 224, generator=gen).to(device)
    rows = (
        siamese_descriptors(torch.rand(batch, 6, generator=gen, dtype=torch.float64), 0.05).float().to(device)
    )
    V, dV = torch.rand(batch, device=device), torch.randn(batch, 6, device=device)

    def step():
        with torch.autocast(device, dtype=torch.bfloat16, enabled=device == "cuda"):
            out = model(images, rows)
        loss = clf_loss(out.float(), V, dV, alpha=1, beta=6, gamma=0.5, dtheta=0.05)["loss"].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if device == "cuda":
            torch.cuda.synchronize()

    seconds = best_of(lambda: [step() for _ in range(steps)], repeats=2) / steps
    return batch / seconds


def _latency(model, views: int, device: str) -> float:
    """Seconds of one batch-1 forward pass."""
    from clfnet.kinematics import siamese_descriptors

    model.eval()
    images = torch.randn(1, views, 3, 224, 224).to(device)
    rows = siamese_descriptors(torch.zeros(1, 6, dtype=torch.float64), 0.05).float().to(device)
    with torch.no_grad():
        return best_of(lambda: model(images, rows), repeats=10)


def _loader_rate(batch: int, device: str, out_dir: str | None) -> float:
    """Samples/s the DataModule's loader (2 workers) delivers, batched augmentation included."""
    import shutil
    import tempfile
    from pathlib import Path

    from clfnet.data.augment import AugmentConfig, prepare_images
    from clfnet.data.config import DatasetConfig
    from clfnet.data.datamodule import ClfDataModule, DataConfig
    from clfnet.data.generate import generate

    root = Path(tempfile.mkdtemp(prefix="clfnet-bench-", dir=out_dir))
    try:
        path = root / "loader.zarr"
        generate(path, DatasetConfig(samples=256, seed=0), workers=2, show_progress=False)
        dm = ClfDataModule(DataConfig(path=str(path), val_fraction=0.1, batch_size=batch * 4, num_workers=2))
        dm.setup()
        cfg = AugmentConfig()

        def load_all():
            n = 0
            for b in dm.train_dataloader():
                prepare_images(b["images"].to(device), cfg, train=True)
                n += len(b["index"])
            return n

        load_all()  # start the workers, open the store
        start = time.perf_counter()
        n = load_all() + load_all()
        return n / (time.perf_counter() - start)
    finally:
        shutil.rmtree(root, ignore_errors=True)


def bench_train(steps: int, batch: int, out_dir: str | None) -> None:
    """Training samples/s (stereo, mono, naive 7-pass Siamese), loader samples/s, batch-1 latency."""
    device = "cuda" if torch.cuda.is_available() else "cpu"
    gen = torch.Generator().manual_seed(0)
    print(f"train: device {device}, batch {batch}, 224x224, channels-last, {torch.get_num_threads()} threads")
    print("| model | training samples/s | batch-1 inference ms |")
    print("|---|---|---|")
    rates = {}
    for name, naive, mode in (
        ("stereo", False, "stereo"),
        ("mono", False, "mono"),
        ("stereo, naive 7-pass Siamese", True, "stereo"),
    ):
        model = _thesis_regressor(mode, naive)
        views = len(views_of(mode))
        rates[name] = _train_rate(model, views, steps, batch, device, gen)
        print(f"| {name} | {rates[name]:.2f} | {1000 * _latency(model, views, device):.1f} |")
    print(
        f"shared-feature Siamese vs naive: {rates['stereo'] / rates['stereo, naive 7-pass Siamese']:.1f}x faster"
    )
    bench_precision(steps, batch=32)
    loader = _loader_rate(batch, device, out_dir)
    print(
        f"loader with augmentation (2 workers, batched augmentation on {device}): {loader:.0f} samples/s "
        f"= {loader / rates['stereo']:.1f}x what the stereo training step consumes"
    )


def _grasp_batch(batch: int, device: str):
    """The default scene at 256x192 and one training batch in it: random images, drawn layouts
    and joints, their exact cLf labels."""
    from clfnet.data.config import DatasetConfig
    from clfnet.data.sampling import draw_cubes
    from clfnet.lyapunov import cube_clf
    from clfnet.sim.scene import CameraConfig, SimConfig

    dataset = DatasetConfig(samples=1, sim=SimConfig(camera=CameraConfig(width=256, height=192)))
    rng = np.random.default_rng(0)
    layouts = [draw_cubes(rng, dataset.sim.scene, dataset.sampling) for _ in range(batch)]
    cubes = torch.from_numpy(np.stack([c for c, _ in layouts]))
    present = torch.from_numpy(np.stack([p for _, p in layouts]))
    joints = torch.from_numpy(rng.uniform(-1, 1, (batch, 6)))
    r = cube_clf(joints, cubes, present, **dataset.clf_scales)
    gen = torch.Generator().manual_seed(0)
    data = {
        "images": torch.randn(batch, 2, 3, 256, 256, generator=gen),
        "joints": joints,
        "cubes": cubes,
        "present": present,
        "V": r.V.float(),
        "dV": r.dV.float(),
    }
    return dataset, {k: v.to(device) for k, v in data.items()}


def bench_precision(steps: int, batch: int) -> None:
    """Training samples/s of the grasp head of configs/learn-grasp.yaml (``make learn-cpu``'s
    without its tool keypoint: stereo, keypoints and glimpses, a 256 input, the ResNet at 128) in
    one run: float32 as the recipe trains it (channels-last), float32 with contiguous images,
    float32 with the network under ``torch.compile`` (issue 37: the float32 path's speed), and bf16
    autocast, Lightning's ``bf16-mixed``. The whole training step; the exact cLf and the camera
    geometry stay in float64 in every variant. A variant that cannot run here is reported with its
    error, not dropped."""

    from clfnet.lit.config import cpu_bf16, load_config
    from clfnet.lit.module import ClfLitModule

    device = "cuda" if torch.cuda.is_available() else "cpu"
    support = "a GPU" if device == "cuda" else (cpu_bf16() or "no bf16 support: emulated")
    dataset, data = _grasp_batch(batch, device)
    print(f"precision: the grasp head of configs/learn-grasp.yaml, batch {batch}, bf16 on {support}")
    print("| variant | training samples/s | loss after the steps |")
    print("|---|---|---|")
    rates = {}
    variants = (  # name, bf16 autocast, channels-last, torch.compile of the network
        ("32-true", False, True, False),
        ("32-true, contiguous images", False, False, False),
        ("32-true, torch.compile", False, True, True),
        ("bf16-mixed", True, True, False),
    )
    for name, bf16, channels_last, compiled in variants:
        torch.manual_seed(0)
        overrides = {"model": {"init": "none"}, "trainer": {"channels_last": channels_last}}
        module = ClfLitModule.from_config(load_config("configs/learn-grasp.yaml", overrides), dataset)
        module.to(device).train()
        if compiled:
            module.model = torch.compile(module.model)
        opt = torch.optim.Adam(module.parameters(), lr=1e-3)
        losses = []

        def step(module=module, opt=opt, bf16=bf16, losses=losses):
            with torch.autocast(device, dtype=torch.bfloat16, enabled=bf16):
                loss = module._terms(data)["loss"].mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            if device == "cuda":
                torch.cuda.synchronize()

        start = time.perf_counter()
        try:
            step()  # the first step allocates (in bf16 packs the weights, compiled it compiles)
        except Exception as error:  # noqa: BLE001 - a variant this machine cannot run is a finding
            print(f"| {name} | failed: {type(error).__name__}: {str(error).splitlines()[0][:120]} | |")
            continue
        first = time.perf_counter() - start
        seconds = best_of(lambda step=step: [step() for _ in range(steps)], repeats=2) / steps
        rates[name] = batch / seconds
        print(f"| {name} | {rates[name]:.1f} (first step {first:.0f} s) | {losses[-1]:.3f} |")
    for name in rates:
        if name != "32-true":
            print(f"{name} vs 32-true: {rates[name] / rates['32-true']:.2f}x the samples/s")
    _augment_rate(batch, device, rates.get("32-true"))


def _augment_rate(batch: int, device: str, step_rate: float | None) -> None:
    """Samples/s of the training augmentation (``prepare_images``, in the training process before
    each step) of stereo pairs stored at 256x192 and at 512x384 (configs/learn-grasp-512.yaml),
    and its share of the recipe's step at 256."""
    from clfnet.data.augment import AugmentConfig, prepare_images

    gen = torch.Generator().manual_seed(0)
    for width, height in ((256, 192), (512, 384)):
        images = torch.randint(0, 256, (batch, 2, height, width, 3), dtype=torch.uint8, generator=gen)
        config = AugmentConfig(size=width)
        seconds = best_of(lambda images=images, config=config: prepare_images(images, config, True, gen), 3)
        line = f"augmentation at {width}x{height} -> {width}: {batch / seconds:.0f} samples/s"
        if width == 256 and step_rate:
            line += f" ({seconds / (seconds + batch / step_rate):.0%} of an augmented 32-true step)"
        print(line)


def _control_rate(head, pool, mode, device, dataset, episodes: int, seconds: float, folder: str) -> dict:
    """The evaluation summary of a random-initialised learned controller (its timing is the point)."""
    from clfnet.control.controllers import LearnedController
    from clfnet.control.episode import EpisodeConfig
    from clfnet.control.runner import Evaluation
    from clfnet.lit.config import load_config
    from clfnet.lit.module import ClfLitModule

    model = {"head": head, "pool": pool, "refine": False, "init": "none"}
    config = load_config(overrides={"model": model, "data": {"mode": mode, "augment_config": {"size": 224}}})
    controller = LearnedController(ClfLitModule.from_config(config, dataset), dataset, device)
    episode = EpisodeConfig(time_limit=seconds, converge_dwell=0)
    evaluation = Evaluation(dataset, episodes, folder, config=episode, record=0, progress=False)
    return evaluation.run(controller).summary


def bench_control(episodes: int, seconds: float, out_dir: str | None) -> None:
    """Closed-loop rate of the learned controllers at batch 1, split by stage: both heads, both
    poolings, stereo and mono, and the grasp head's cost relative to the thesis head's.

    Random-initialised networks at the default 224x224 input and the default 320x240 cameras:
    the rate does not depend on the weights (the convergence stop is off, so every episode runs
    its full length).
    """
    import shutil
    import tempfile

    from clfnet.data.config import DatasetConfig

    dataset = DatasetConfig(samples=1)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    cam = dataset.sim.camera
    print(
        f"control: {episodes} episodes x {seconds} s simulated, cameras {cam.width}x{cam.height} "
        f"({dataset.sim.render.renderer} renderer), network input 224x224, {torch.get_num_threads()} threads"
    )
    print(
        "| head | pool | mode | device | render ms | inference ms | physics ms | loop Hz | render + inference Hz |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    root = tempfile.mkdtemp(prefix="clfnet-bench-", dir=out_dir)
    inference: dict[tuple, float] = {}
    try:
        for pool in ("avg", "spatial_softmax"):
            for mode in ("stereo", "mono"):
                for head in ("thesis", "grasp"):
                    for device in devices:
                        folder = f"{root}/{head}-{pool}-{mode}-{device}"
                        s = _control_rate(head, pool, mode, device, dataset, episodes, seconds, folder)
                        ms = s["step_ms"]
                        inference[head, pool, mode, device] = ms["inference"]
                        print(
                            f"| {head} | {pool} | {mode} | {device} | {ms['render']:.1f} | {ms['inference']:.1f} | "
                            f"{ms['physics']:.1f} | {s['control_rate_hz']:.1f} | "
                            f"{s['control_rate_without_physics_hz']:.1f} |"
                        )
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print("grasp head inference / thesis head inference (goal: at most 1.10):")
    for (head, pool, mode, device), ms in inference.items():
        if head == "grasp":
            print(f"  {pool} {mode} {device}: {ms / inference['thesis', pool, mode, device]:.2f}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m clfnet.bench")
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("labels")
    p.add_argument("--samples", type=int, default=100_000)
    p = sub.add_parser("data")
    p.add_argument("--samples", type=int, default=1024)
    p.add_argument("--dir", default=None, help="where the temporary stores go")
    p = sub.add_parser("train")
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--dir", default=None)
    p = sub.add_parser("precision", help="the grasp head's training step only (part of train)")
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--batch", type=int, default=32)
    p = sub.add_parser("control")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per episode")
    p.add_argument("--dir", default=None)
    p = sub.add_parser("loop")
    p.add_argument(
        "--checkpoint", required=True, help="as clfnet evaluate's (make bench-loop: the Makefile's RECIPE)"
    )
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--dir", default="runs/bench-loop", help="where each run's evaluations are kept")
    p.add_argument(
        "--ways",
        type=lambda text: [int(i) for i in text.split(",")],
        default=None,
        help="indices of clfnet.bench_loop.LOOP_WAYS, 0 (the reference) first; default all",
    )
    p.add_argument("--root", help="an earlier run's folder: its finished ways are read back")
    p = sub.add_parser("render")
    p.add_argument("--repeats", type=int, default=5)
    p = sub.add_parser("inference")
    p.add_argument("--batch", type=int, action="append", help="batch sizes (default 1, 4, 8)")
    p.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args(argv)
    if args.what == "inference":
        bench_inference(tuple(args.batch or (1, 4, 8)), args.repeats)
    elif args.what == "loop":
        bench_loop(args.checkpoint, args.episodes, args.workers, args.dir, args.ways, args.root)
    elif args.what == "render":
        bench_render(args.repeats)
    elif args.what == "labels":
        bench_labels(args.samples)
    elif args.what == "data":
        bench_data(args.samples, args.dir)
    elif args.what == "train":
        bench_train(args.steps, args.batch, args.dir)
    elif args.what == "precision":
        bench_precision(args.steps, args.batch)
    elif args.what == "control":
        bench_control(args.episodes, args.seconds, args.dir)


if __name__ == "__main__":
    main()
