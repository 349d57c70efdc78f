"""Two evaluations of one controller on the same scenes, without and with the table's barrier
(issue 37, ``EpisodeConfig.table_barrier``), paired scene by scene over seeds; or of any two
controllers on the same scenes (``--names`` says what to call them), each trained once or
several times.

Per seed: reach and grasp of each, the episodes the barrier acted in (``barrier_steps``), those it
did not act in that end as the plain ones did, and the scenes whose result changed; pooled over
the seeds: both rates and the paired change with its interval and exact McNemar p.

    .venv/bin/python notebooks/barrier_pairs.py \\
        'runs/robustness-epochs-s{s}/learned-grasp-stereo-9f367dea' \\
        'runs/robustness-toolb20-s{s}/learned-grasp-stereo-9f367dea' 0,1,3
    .venv/bin/python notebooks/barrier_pairs.py --names tool,grid \\
        'runs/robustness-gridb-s{s}/learned-grasp-stereo-4ffca8a1' \\
        'runs/robustness-gridb-s{s}/learned-grasp-stereo-17464aec' 0,1,3

Each argument is a pattern with ``{s}`` for the seed: an ``episodes.jsonl`` (``clfnet
evaluate``'s) or a ``clfnet robustness`` cell's folder (its ``nominal/episodes.jsonl``). Several
trainings of each (another ``trainer.seed``) are comma-separated patterns, in the same order on
both sides: each pair of trainings gets its own lines, and the pooled change is over scenes x
trainings as ``clfnet compare`` pools its training seeds (the interval over scenes, McNemar over
the scene x training pairs):

    .venv/bin/python notebooks/barrier_pairs.py --names plain,ema \\
        'runs/robustness-gridb-s{s}/learned-grasp-stereo-4ffca8a1,runs/robustness-gridb-s{s}/learned-grasp-stereo-964eadaf' \\
        'runs/robustness-gridb-s{s}/learned-grasp-stereo-EMA0,runs/robustness-gridb-s{s}/learned-grasp-stereo-EMA1' 0,1
"""

import argparse
import collections
import json

import numpy as np

from clfnet.compare.stats import paired_difference
from clfnet.control.stats import wilson


def episodes_path(path: str) -> str:
    """An ``episodes.jsonl`` as it is, or a ``clfnet robustness`` cell's folder's nominal one."""
    return path if path.endswith(".jsonl") else path + "/nominal/episodes.jsonl"


def rows(path: str) -> dict[int, dict]:
    """An evaluation's episodes by scene index."""
    with open(episodes_path(path)) as f:
        return {row["index"]: row for row in map(json.loads, list(f)[1:])}


def one_seed(plain: dict, guarded: dict, names: tuple[str, str]) -> tuple[list[int], str]:
    """The scenes both hold, and the seed's line of figures (the two called ``names``)."""
    common = sorted(set(plain) & set(guarded))
    if any(plain[i]["V"][0] != guarded[i]["V"][0] for i in common):
        raise SystemExit("the two evaluations are not of the same scenes (their first true V differ)")
    acted = [i for i in common if guarded[i].get("barrier_steps", 0) > 0]
    alone = [i for i in common if i not in acted]
    same = sum(plain[i]["outcome"] == guarded[i]["outcome"] for i in alone)
    changed = [
        (i, plain[i]["outcome"], guarded[i]["outcome"])
        for i in common
        if (plain[i]["reached"], plain[i]["grasped"]) != (guarded[i]["reached"], guarded[i]["grasped"])
    ]

    def count(r, key):
        return sum(bool(r[i][key]) for i in common)

    def misses(r):
        return dict(collections.Counter(r[i]["outcome"] for i in common if not r[i]["grasped"]))

    line = (
        f"{len(common)} scenes; reach {count(plain, 'reached')} -> {count(guarded, 'reached')}, grasp "
        f"{count(plain, 'grasped')} -> {count(guarded, 'grasped')}; the barrier acted in {len(acted)}, "
        f"{same} of the other {len(alone)} ended as the {names[0]} ones\n"
        f"  not grasped: {names[0]} {misses(plain)}, {names[1]} {misses(guarded)}\n  changed: {changed}"
    )
    return common, line


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("plain", help="the first evaluation, a pattern with {s} (trainings comma-separated)")
    p.add_argument("barrier", help="the second, the same way")
    p.add_argument("seeds", help="comma-separated seeds, for example 0,1,3")
    p.add_argument("--names", default="plain,barrier", help="what to call the two, comma-separated")
    args = p.parse_args()
    first, second = args.names.split(",")
    pairs = list(zip(args.plain.split(","), args.barrier.split(","), strict=True))
    pooled = {key: ([[] for _ in pairs], [[] for _ in pairs]) for key in ("reached", "grasped")}
    for seed in (int(s) for s in args.seeds.split(",")):
        trainings = [(rows(a.format(s=seed)), rows(b.format(s=seed))) for a, b in pairs]
        scenes = set.intersection(*(set(a) & set(b) for a, b in trainings))
        for t, (plain, guarded) in enumerate(trainings):
            plain, guarded = ({i: r[i] for i in scenes} for r in (plain, guarded))
            common, line = one_seed(plain, guarded, (first, second))
            print(f"seed {seed}{f', training {t}' if len(pairs) > 1 else ''}: {line}")
            for key, (a, b) in pooled.items():
                a[t].extend(bool(plain[i][key]) for i in common)
                b[t].extend(bool(guarded[i][key]) for i in common)
    for key, (a, b) in pooled.items():
        d = paired_difference(np.array(a), np.array(b))
        n, hits = d["pairs"], int(np.array(b).sum())
        lo, hi = wilson(hits, n)
        print(
            f"{key}: {first} {100 * d['a']:.1f}%, {second} {100 * d['b']:.1f}% ({100 * lo:.1f}-{100 * hi:.1f}) "
            f"of {n}; change {-100 * d['difference']:+.1f} points ({-100 * d['high']:+.1f} to "
            f"{-100 * d['low']:+.1f}), {d['only_b']} scenes to {d['only_a']}, exact McNemar p = {d['p']:.2g}"
        )


if __name__ == "__main__":
    main()
