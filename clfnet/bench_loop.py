"""The closed loop's benchmarks (issue 34), behind ``make bench-inference``, ``make bench-render``
and ``make bench-loop``: inference as the loop calls it, the loop's rendering, and a trained
controller's evaluation run several ways side by side on the same scenes."""

from __future__ import annotations

import time

import numpy as np
import torch

from clfnet.sim.scene import Scene


def best_of(fn, repeats: int = 5) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def _observations(batch: int, gen) -> list:
    """``batch`` observations of random 256x192 stereo images at one arm configuration."""
    import numpy as np

    from clfnet.control.protocol import Observation

    theta = np.array([0.0, -1.2, 1.5, -1.9, -1.57, 0.0])
    views = ("left", "right")
    return [
        Observation(
            theta, {v: gen.integers(0, 256, (192, 256, 3), dtype=np.uint8) for v in views}, None, None
        )
        for _ in range(batch)
    ]


def bench_inference(batches: tuple[int, ...], repeats: int) -> None:
    """Milliseconds per call of ``make learn-cpu``'s stereo grasp head as the closed loop calls it
    (``LearnedController.answer`` on ``batch`` observations of 256x192 camera images: the image
    preparation, the network, the exact cLf), its network in eager PyTorch and in ONNX Runtime;
    beside them the ``torch.export`` program of the whole controller (images to velocity), which
    the registered pyfunc model runs. Batch sizes ``batches`` (a lockstep worker's K), 1 and 2
    threads, random weights (the time does not depend on them)."""
    import numpy as np

    from clfnet.control.controllers import LearnedController
    from clfnet.data.config import DatasetConfig
    from clfnet.export import export_program
    from clfnet.lit.config import load_config
    from clfnet.lit.module import ClfLitModule
    from clfnet.sim.scene import CameraConfig, SimConfig

    recipe = load_config("configs/learn-grasp.yaml", {"model": {"init": "none"}})
    dataset = DatasetConfig(samples=1, sim=SimConfig(camera=CameraConfig(width=256, height=192)))
    torch.manual_seed(0)
    module = ClfLitModule.from_config(recipe, dataset).eval()
    controllers = {
        runtime: LearnedController(module, dataset, runtime=runtime) for runtime in ("eager", "onnxruntime")
    }
    program = export_program(module, dataset).module()
    gen = np.random.default_rng(0)
    print(f"inference: the grasp head of configs/learn-grasp.yaml, stereo 256x192 images, best of {repeats}")
    print("| network | threads | batch | ms per call | ms per observation |")
    print("|---|---|---|---|---|")
    threads_before = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            for batch in batches:
                obs = _observations(batch, gen)
                calls = {
                    f"loop, {runtime}": lambda c=c, o=obs: LearnedController.answer(c.lanes(len(o)), o)
                    for runtime, c in controllers.items()
                }
                images = torch.from_numpy(
                    np.stack([np.stack([o.images["left"], o.images["right"]]) for o in obs])
                )
                joints = torch.from_numpy(np.stack([o.theta for o in obs]))
                calls["pyfunc's torch.export program"] = lambda x=images, j=joints: program(x, j)
                for name, call in calls.items():
                    with torch.no_grad():
                        call()  # warm-up
                        seconds = best_of(call, repeats=repeats)
                    print(
                        f"| {name} | {threads} | {batch} | {1000 * seconds:.1f} | {1000 * seconds / batch:.1f} |"
                    )
    finally:
        torch.set_num_threads(threads_before)


def _render_time(scene: Scene, render, repeats: int) -> tuple[float, np.ndarray]:
    """ms per image of ``render(scene)`` (best of ``repeats`` rounds of 10) and its last image."""
    image = render(scene)
    return 100 * best_of(lambda: [render(scene) for _ in range(10)], repeats=repeats), image


def bench_render(repeats: int) -> None:
    """The closed loop's rendering at the recipe's 256x192 cameras (one image, the left camera, a
    start of held-out scene 0): TinyRenderer with and without the segmentation mask, pybullet's
    OpenGL renderer through EGL where its plugin loads (on a CPU: Mesa's llvmpipe), TinyRenderer at
    half the resolution upsampled (fewer pixels, not the same image); the mean absolute pixel
    difference (0-255) from the loop's image beside each."""
    from clfnet.control.episode import EpisodeConfig
    from clfnet.control.scenes import draw_scenario
    from clfnet.data.config import DatasetConfig
    from clfnet.sim.scene import CameraConfig, RenderConfig, SimConfig

    def world(renderer="tiny", scale=1):
        camera = CameraConfig(width=256 // scale, height=192 // scale)
        return SimConfig(camera=camera, render=RenderConfig(renderer=renderer))

    dataset = DatasetConfig(samples=1, sim=world())
    with Scene(dataset.sim) as scene:
        scenario = draw_scenario(0, 0, "heldout", scene, dataset, EpisodeConfig())

    def staged(sim):
        scene = Scene(sim)
        scene.set_cubes(scenario.cubes, scenario.present)
        scene.set_joints(scenario.start, dataset.sampling.half_opening)
        return scene

    rows = {}
    with staged(world()) as scene:
        rows["TinyRenderer, image and segmentation mask (scene.render)"] = _render_time(
            scene, lambda s: s.render("left")[0], repeats
        )
        rows["TinyRenderer, image only (scene.image: the loop's)"] = _render_time(
            scene, lambda s: s.image("left"), repeats
        )
    with staged(world(scale=2)) as scene:
        rows["TinyRenderer at 128x96, upsampled 2x"] = _render_time(
            scene, lambda s: s.image("left").repeat(2, 0).repeat(2, 1), repeats
        )
    try:
        with staged(world("egl")) as scene:
            rows["OpenGL through EGL (Mesa llvmpipe on a CPU)"] = _render_time(
                scene, lambda s: s.image("left"), repeats
            )
    except RuntimeError as e:
        print(f"EGL: {e}")
    reference = rows["TinyRenderer, image only (scene.image: the loop's)"][1].astype(float)
    print(f"render: the left camera at 256x192, held-out scene 0's start, best of {repeats} x 10 images")
    print("| renderer | ms per image | mean abs difference from the loop's image (0-255) |")
    print("|---|---|---|")
    for name, (ms, image) in rows.items():
        print(f"| {name} | {ms:.1f} | {np.abs(image.astype(float) - reference).mean():.2f} |")


#: The ways of running the closed loop ``bench_loop`` times: (name, lockstep K, runtime, render
#: scale). The first, one episode at a time in eager PyTorch at full resolution, is the reference.
LOOP_WAYS = (
    ("one at a time, eager (reference)", 1, "eager", 1),
    ("lockstep 4, eager", 4, "eager", 1),
    ("lockstep 8, eager", 8, "eager", 1),
    ("lockstep 8, onnxruntime", 8, "onnxruntime", 1),
    ("lockstep 8, onnxruntime, render scale 2", 8, "onnxruntime", 2),
)


def bench_loop(
    checkpoint: str, episodes: int, workers: int, out_dir: str, ways: list[int] | None = None, root=None
) -> None:
    """A learned controller's held-out evaluation (seed 0) run the ways ``ways`` (indices of
    :data:`LOOP_WAYS`, the reference 0 first) on the same scenes: wall time, reach and grasp, and
    episode by episode against the reference: how many outcomes and step counts are equal, the
    largest difference of the final position error, and the exact McNemar p of reach (the render
    scale changes the images). Each way's wall time is kept in its folder (``wall_s.txt``): with
    ``root`` (an earlier run's folder) a way finished there is read back with it, not run again."""
    import dataclasses
    import tempfile
    from pathlib import Path

    from clfnet.control.controllers import LearnedController
    from clfnet.control.episode import EpisodeConfig
    from clfnet.control.runner import Evaluation

    ways = list(range(len(LOOP_WAYS))) if ways is None else ways
    if ways[0] != 0:
        raise ValueError("--ways starts with the reference, 0")
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    root = Path(root or tempfile.mkdtemp(prefix="bench-loop-", dir=out_dir))
    print(f"loop: {checkpoint}, {episodes} held-out episodes of seed 0, {workers} workers")
    print(f"(the evaluations are kept in {root})")
    print(
        "| way | wall s | x faster | reach | grasp | equal outcomes | equal steps "
        "| largest final error difference m | reach McNemar p |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    reference = None
    for name, k, runtime, scale in (LOOP_WAYS[i] for i in ways):
        controller = LearnedController.from_spec(checkpoint, runtime=runtime)
        config = dataclasses.replace(EpisodeConfig(), render_scale=scale)
        folder = root / "-".join(str(part) for part in (k, runtime, scale))
        evaluation = Evaluation(
            controller.dataset,
            episodes,
            folder,
            config=config,
            record=0,
            progress=False,
            workers=workers,
            lockstep=k,
        )
        timed = folder / "wall_s.txt"
        if folder.exists() and not timed.is_file():
            raise ValueError(f"{folder} holds an untimed (interrupted) way: delete it or give another --root")
        t0 = time.perf_counter()
        result = evaluation.run(controller)
        if not timed.is_file():
            timed.write_text(f"{time.perf_counter() - t0:.1f}\n")
        wall = float(timed.read_text())
        reference = reference or (wall, result.rows)
        print(_way_row(name, wall, result, reference), flush=True)


def _way_row(name: str, wall: float, result, reference: tuple[float, list[dict]]) -> str:
    """One way's row of the table: against the reference's wall time and rows, scene by scene."""
    from clfnet.control.stats import paired

    pairs = list(zip(reference[1], result.rows, strict=True))
    same = sum(a["outcome"] == b["outcome"] and a["grasped"] == b["grasped"] for a, b in pairs)
    steps = sum(a["steps"] == b["steps"] for a, b in pairs)
    error = max(abs(a["position_error"] - b["position_error"]) for a, b in pairs)
    s = result.summary
    return (
        f"| {name} | {wall:.0f} | {reference[0] / wall:.2f} | {s['reach_rate']:.0%} | {s['grasp_rate']:.0%} "
        f"| {same}/{len(pairs)} | {steps}/{len(pairs)} | {error:.1e} "
        f"| {paired(reference[1], result.rows, 'reached')['p']:.2f} |"
    )
