"""One episode replayed step by step, to see why a learned controller drives away from a cube it
has reached during the settle (issue 37, ``EpisodeConfig.settle_time``).

Per control step from the reach on: the true V, the controller's V, the tool's distance from the
target cube, how far the controller's estimate of that cube is from it (mm, and its yaw error in
degrees modulo the cube's 90-degree symmetry), and the presence mask
the cLf was built over (which cubes the network said were on the table). If the target drops
out of the mask, the cLf's minimum moves to another cube and the servo follows it.

    .venv/bin/python notebooks/settle_drift.py runs/checkpoints/grasp-stereo-c124a34d59/last.ckpt \\
        --seed 3 --scene 19 --set settle_time=2 [--presence episode]
"""

import argparse
import tempfile
from pathlib import Path

import numpy as np

from clfnet.config import build, parse_overrides
from clfnet.control import plan
from clfnet.control.controllers import LearnedController
from clfnet.control.episode import EpisodeConfig, run_episode
from clfnet.control.perturb import Perturbation
from clfnet.control.pool import Episodes


def yaw_deg(pose: np.ndarray) -> float:
    """A cube's yaw about the table's normal (degrees) from its pose (position, quaternion xyzw)."""
    x, y, z, w = pose[3:7]
    return float(np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))))


def replay(episodes: Episodes, index: int, every: int) -> None:
    with episodes.world() as scene:
        scenario, disturbance = episodes._scenario(index, scene)
        result = run_episode(
            scene, scenario, episodes.controller, episodes.config, episodes.dataset, True, disturbance
        )
    print(
        f"scene {index}: reached {result.reached} at step {result.steps}, settle {result.settle} "
        f"({result.settle_steps} steps), grasped {result.grasped}, close_offset_m "
        f"{np.round(np.asarray(result.close_offset_m or [np.nan] * 3) * 1000, 1).tolist()} mm"
    )
    start = max(0, result.steps - 3)
    from clfnet.kinematics import tcp_pose

    def tool(state):
        return tcp_pose(np.asarray(state["theta"]))[:3, 3].numpy()

    # the target: the cube nearest the tool at the reach
    at = result.states[min(result.steps, len(result.states) - 1)]
    distance = np.linalg.norm(np.asarray(at["cubes"])[:, :3] - tool(at), axis=-1)
    target = int(np.argmin(np.where(scenario.present, distance, np.inf)))
    for step, state in enumerate(result.states):
        if step < start or (step - start) % every:
            continue
        cubes = np.asarray(state["cubes"])
        pred = np.asarray(state["cubes_pred"]) if state["cubes_pred"] is not None else None
        error = np.nan if pred is None else 1000 * np.linalg.norm(pred[target, :3] - cubes[target, :3])
        yaw = np.nan if pred is None else (yaw_deg(pred[target]) - yaw_deg(cubes[target]) + 45) % 90 - 45
        print(
            f"  step {step:4d}: V {result.V[step]:.4f}  V_pred {result.V_pred[step]:.4f}  tool-cube "
            f"{1000 * np.linalg.norm(tool(state) - cubes[target, :3]):6.1f} mm  estimate off {error:5.1f} mm "
            f"{yaw:+5.1f} deg  "
            f"present {state['present_pred']} (target {target}, true {list(map(bool, scenario.present))})"
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scene", type=int, action="append", required=True)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an EpisodeConfig field")
    p.add_argument("--presence", default="step", choices=("step", "episode"), help="as clfnet evaluate's")
    p.add_argument("--yaw-far", type=float, metavar="M", help="as clfnet evaluate's --yaw far --yaw-far M")
    p.add_argument("--every", type=int, default=5, help="print every N-th step")
    args = p.parse_args()
    learned = LearnedController.load(args.checkpoint).holding_presence(args.presence)
    if args.yaw_far is not None:
        learned = learned.holding_yaw("far", args.yaw_far)
    dataset = plan.evaluation_scene([learned], None)
    config = build(EpisodeConfig, parse_overrides(args.set), where="episode")
    with tempfile.TemporaryDirectory() as out:
        episodes = Episodes(learned, dataset, args.seed, "heldout", config, Path(out), 0, Perturbation())
        for index in args.scene:
            replay(episodes, index, args.every)


if __name__ == "__main__":
    main()
