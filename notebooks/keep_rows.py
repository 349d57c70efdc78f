"""Keep an evaluation's outcomes in the repository, so that a later session can pair against them.

``runs/`` does not survive a new machine, and a cell's ``episodes.jsonl`` is about 2 MB of
per-step traces. This writes its header and, per episode, all but those traces (outcome, reached,
grasped, failure class, errors, settle, where the fingers closed, ...), the first true V (which
``notebooks/barrier_pairs.py`` checks to know two evaluations drove the same scenes) and the last
step's error of the target's estimate: about 80 kB for 100 episodes, readable by
``barrier_pairs.py`` as it is.

    .venv/bin/python notebooks/keep_rows.py \\
        runs/robustness-512t1-s0/learned-grasp-stereo-7f277ccc docs/rows/512-7f277ccc-s0.jsonl
"""

import argparse
import json
import os

from barrier_pairs import episodes_path  # beside this script

#: An episode row's per-step traces (``clfnet.control.episode.EpisodeResult``), dropped ...
PER_STEP = ("V_pred", "shadow_cosine", "shadow_descent", "states")
#: ... and those of which the first (the true V: the scene) or the last step (the target's error) is kept.
FIRST, LAST = ("V",), ("shadow_target_error_m", "shadow_target_error_deg")


def trimmed(row: dict) -> dict:
    """One episode's row without its per-step traces but their first or last step."""
    kept = {k: v for k, v in row.items() if k not in PER_STEP}
    kept.update({k: row[k][:1] for k in FIRST} | {k: row[k][-1:] for k in LAST})
    return kept


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", help="an episodes.jsonl, or a clfnet robustness cell's folder")
    parser.add_argument("out", help="the trimmed .jsonl to write")
    args = parser.parse_args()
    path = episodes_path(args.source)
    if not os.path.isfile(path):
        parser.error(f"no evaluation at {path}")
    with open(path) as f:
        header, *episodes = f
    with open(args.out, "w") as f:
        f.write(header)
        for line in episodes:
            f.write(json.dumps(trimmed(json.loads(line))) + "\n")
    print(f"{len(episodes)} episodes of {path} -> {args.out}")


if __name__ == "__main__":
    main()
