"""How a grasp head's yaw estimate of its target changes as the tool nears the cube (issue 37).

Reads evaluations' ``episodes.jsonl`` (each step's ``shadow_target_error_deg``: the estimated
target yaw's error, and ``V``: the true cLf, 0 at the grasp pose and growing with the distance
to it) and prints, per evaluation, the share of steps whose yaw estimate is more than 10 degrees
off (the reach test's tolerance) in bands of the true V, and per episode the error of its first
step against its last step's with V at least 0.5 (the tool still far from the cube).

    .venv/bin/python notebooks/yaw_by_distance.py 0,1,3 \\
        'runs/robustness-gridb-s{s}/learned-grasp-stereo-4ffca8a1' \\
        'runs/robustness-gridb-s{s}/learned-grasp-stereo-17464aec'

Each pattern has ``{s}`` for the scene seed: an ``episodes.jsonl`` or a ``clfnet robustness``
cell's folder (its ``nominal/episodes.jsonl``).
"""

import argparse
import json

import numpy as np

#: Bands of the true V (upper bounds), from the grasp pose outwards.
BANDS = (0.2, 0.5, 1.0, 2.0, np.inf)
#: The reach test's yaw tolerance (degrees).
TOLERANCE = 10.0
#: The true V from which the tool counts as far from the cube.
FAR_V = 0.5


def episodes(path: str) -> list[dict]:
    path = path if path.endswith(".jsonl") else path + "/nominal/episodes.jsonl"
    with open(path) as f:
        return [json.loads(line) for line in list(f)[1:]]


def steps(row: dict) -> tuple[np.ndarray, np.ndarray]:
    """An episode's per-step yaw errors and true V, where the target's estimate exists."""
    error = np.array(row["shadow_target_error_deg"], dtype=float)
    v = np.array(row["V"][: len(error)], dtype=float)
    known = np.isfinite(error)
    return error[known], v[known]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("seeds", help="comma-separated scene seeds, for example 0,1,3")
    p.add_argument("evaluations", nargs="+", help="patterns with {s}")
    args = p.parse_args()
    for pattern in args.evaluations:
        rows = [r for s in args.seeds.split(",") for r in episodes(pattern.format(s=int(s)))]
        errors, values = map(np.concatenate, zip(*(steps(r) for r in rows), strict=True))
        band = np.digitize(values, BANDS)
        shares = [
            f"V<{BANDS[b]:g}: {100 * (errors[band == b] > TOLERANCE).mean():.1f}% of {int((band == b).sum())}"
            for b in range(len(BANDS))
            if (band == b).any()
        ]
        first, far, missed = [], [], []
        for r in rows:
            e, v = steps(r)
            if len(e):
                first.append(e[0])
                far.append(e[np.nonzero(v >= FAR_V)[0][-1]] if (v >= FAR_V).any() else e[0])
                missed.append(not r["reached"])
        first, far, missed = np.array(first), np.array(far), np.array(missed)
        print(f"{pattern}: {len(rows)} episodes")
        print(f"  steps more than {TOLERANCE:g} degrees off, by true V: " + ", ".join(shares))
        print(
            f"  episodes more than {TOLERANCE:g} degrees off at their first step: {(first > TOLERANCE).sum()}, "
            f"at their last step with V >= {FAR_V:g}: {(far > TOLERANCE).sum()} "
            f"({(far[missed] > TOLERANCE).sum()} of the {missed.sum()} unreached, "
            f"{(far[~missed] > TOLERANCE).sum()} of the {(~missed).sum()} reached)"
        )


if __name__ == "__main__":
    main()
