"""Where the fingers closed, for the grasps that lifted and those that did not (issue 37,
``EpisodeResult.close_offset_m``, ``EpisodeConfig.settle_time``).

Per evaluation: the grasps attempted after a reach, split into lifted and not, with the cube's
centre in the tool frame when the fingers closed (z: how far below the fingertips, the approach
axis; x across the fingers; y along their closing), the yaw error at the end of the reach, and
how the settle ended; then each miss on its own line, the reaches whose settle failed (a cube
knocked: nothing is grasped) and the misses that did not reach.

    .venv/bin/python notebooks/grasp_close.py \\
        'runs/robustness-settle0-s{s}/learned-grasp-stereo-4ffca8a1' \\
        'runs/robustness-settle2-s{s}/learned-grasp-stereo-4ffca8a1' --seeds 0,1,3
"""

import argparse
import collections

import numpy as np
from barrier_pairs import rows


def describe(values: list[float], scale: float = 1000) -> str:
    """Median and the 10th-90th percentile range, times ``scale`` (m to mm by default)."""
    if not values:
        return "-"
    q = scale * np.percentile(values, [50, 10, 90])
    return f"{q[0]:.1f} ({q[1]:.1f} to {q[2]:.1f})"


def report(episodes: dict[int, dict]) -> None:
    after = [r for r in episodes.values() if r["reached"] and r.get("close_offset_m") is not None]
    for lifted in (True, False):
        group = [r for r in after if r["grasped"] == lifted]
        offsets = np.array([r["close_offset_m"] for r in group]).reshape(-1, 3)
        print(
            f"  reached and {'lifted' if lifted else 'not lifted'}: {len(group)}; cube centre below "
            f"the fingertips {describe(offsets[:, 2].tolist())} mm, across {describe(np.abs(offsets[:, 0]).tolist())}, "
            f"along the closing {describe(np.abs(offsets[:, 1]).tolist())}; yaw at the reach "
            f"{describe([r['angle_error_deg'] for r in group], 1)} deg; settle "
            f"{dict(collections.Counter(r.get('settle') for r in group))}"
        )
    for r in after:
        if not r["grasped"]:
            x, y, z = (1000 * v for v in r["close_offset_m"])
            print(
                f"    scene {r['index']}: lift {1000 * r['lift']:.0f} mm, offset x {x:+.1f} y {y:+.1f} z "
                f"{z:+.1f} mm, yaw {r['angle_error_deg']:.1f} deg, settle {r.get('settle')} "
                f"({r.get('settle_steps', 0)} steps)"
            )
    lost = [r["settle"] for r in episodes.values() if r["reached"] and not r["grasp_attempted"]]
    print(f"  reached, then a failure in the settle (nothing grasped): {dict(collections.Counter(lost))}")
    unreached = [r for r in episodes.values() if not r["reached"] and not r["grasped"]]
    print(f"  not reached and not grasped: {dict(collections.Counter(r['outcome'] for r in unreached))}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("evaluations", nargs="+", help="patterns with {s} for the seed (as barrier_pairs.py's)")
    p.add_argument("--seeds", default="0", help="comma-separated seeds")
    args = p.parse_args()
    for pattern in args.evaluations:
        for seed in args.seeds.split(","):
            print(f"{pattern.format(s=seed)}:")
            report(rows(pattern.format(s=seed)))


if __name__ == "__main__":
    main()
