"""The paired statistics of two variants driven in the same scenes with the same training seeds:
each one's rates, their difference with a bootstrap interval, the exact McNemar test, the smallest
difference the budget could detect; and the same per view bin (``clfnet.viewbins``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

OUTCOMES = ("reached", "grasped")
ALPHA = 0.05  # the tests' level, two-sided


def min_pairs(alpha: float = ALPHA) -> int:
    """The fewest scene x seed pairs with which the exact McNemar test can reach ``p < alpha`` at
    all (every pair discordant, all one way): 6 at 5%."""
    from clfnet.control.stats import mcnemar_p

    n = 1
    while mcnemar_p(n, 0) >= alpha:
        n += 1
    return n


def detectable_difference(pairs: int, discordant: float, alpha: float = 0.05, power: float = 0.8) -> float:
    """The smallest difference of two rates that the two-sided McNemar test on ``pairs`` paired
    outcomes detects with ``power`` at level ``alpha``, when a fraction ``discordant`` of the pairs
    disagree (Connor's normal approximation, n = (z_a sqrt(psi) + z_b sqrt(psi - d^2))^2 / d^2,
    solved for d with scipy); NaN where no pair disagreed or too few pairs for any."""
    from scipy import optimize, stats

    z_a, z_b = stats.norm.ppf(1 - alpha / 2), stats.norm.ppf(power)
    psi = discordant
    if psi <= 0 or pairs <= z_a**2:
        return math.nan

    def gap(d):
        return pairs * d**2 - (z_a * math.sqrt(psi) + z_b * math.sqrt(max(psi - d**2, 0.0))) ** 2

    return float(optimize.brentq(gap, 1e-9, math.sqrt(psi)))


def mean_interval(values, confidence: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """The mean of ``values`` and its BCa bootstrap interval (``scipy.stats.bootstrap``); where
    every value is alike (all 0, say) there is nothing to resample and the interval is the mean."""
    from scipy import stats

    values = np.asarray(values, dtype=float)
    mean = float(values.mean())
    if np.ptp(values) == 0:
        return mean, mean, mean
    found = stats.bootstrap(
        (values,), np.mean, confidence_level=confidence, method="BCa", rng=np.random.default_rng(seed)
    )
    return mean, float(found.confidence_interval.low), float(found.confidence_interval.high)


def paired_difference(a, b, confidence: float = 0.95, power: float = 0.8, seed: int = 0) -> dict:
    """Two variants' outcomes (True where the episode reached, say) in the same scenes with the same
    training seeds, as ``(seeds, scenes)`` arrays: each one's rate and its spread over seeds; the
    paired difference a - b with a bootstrap interval over scenes (``scipy.stats.bootstrap``,
    BCa, of each scene's difference averaged over the seeds); the exact McNemar test on the
    discordant scene x seed pairs (:func:`~clfnet.control.stats.paired_counts`); and the smallest difference this
    many pairs could detect at the discordance seen (:func:`detectable_difference`)."""
    from clfnet.control.stats import paired_counts

    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.ndim != 2 or a.shape != b.shape:
        raise ValueError(
            f"paired outcomes must be two (seeds, scenes) arrays of one shape, got {a.shape}, {b.shape}"
        )
    per_scene = (a.astype(float) - b.astype(float)).mean(axis=0)
    difference, low, high = mean_interval(per_scene, confidence, seed)
    counts = paired_counts(a, b)
    only_a, only_b, p = counts["only_a"], counts["only_b"], counts["p"]
    rates_a, rates_b = a.mean(axis=1), b.mean(axis=1)
    return {
        "a": float(rates_a.mean()),
        "a_sd": float(rates_a.std(ddof=1)) if len(rates_a) > 1 else math.nan,
        "b": float(rates_b.mean()),
        "b_sd": float(rates_b.std(ddof=1)) if len(rates_b) > 1 else math.nan,
        "difference": difference,
        "low": low,
        "high": high,
        "only_a": only_a,
        "only_b": only_b,
        "pairs": int(a.size),
        "p": p,
        "detectable": detectable_difference(a.size, (only_a + only_b) / a.size, 1 - confidence, power),
    }


def _outcomes(episodes_of, name: str, seeds: list[int], key: str) -> np.ndarray:
    return np.array([[e[key] for e in episodes_of[name, seed]] for seed in seeds], dtype=bool)


def check_pairing(rows: list[dict], episodes_of: dict) -> None:
    """Both variants drove the same scenes: the same scene seed and kind in every evaluation, and
    the same episode indices for every training seed."""
    scenes = {(r["scene_seed"], r["scenes"]) for r in rows}
    if len(scenes) > 1:
        raise ValueError(
            f"the evaluations drove different scene sets {sorted(scenes)}: they cannot be paired"
        )
    indices = {tuple(e["index"] for e in found) for found in episodes_of.values()}
    if len(indices) > 1:
        raise ValueError("the variants' evaluations hold different episodes: they cannot be paired")


def paired_variants(rows: list[dict], episodes_of: dict) -> dict:
    """The first variant against the second, episode by episode over the seeds both trained, for
    reach and grasp (:func:`paired_difference`); empty where a side is missing."""
    names = list(dict.fromkeys(r["variant"] for r in rows))
    seeds = sorted({r["seed"] for r in rows})
    if len(names) != 2 or not all((n, s) in episodes_of for n in names for s in seeds):
        return {}
    check_pairing(rows, episodes_of)
    a, b = names
    return {
        key: paired_difference(*(_outcomes(episodes_of, n, seeds, key) for n in names)) for key in OUTCOMES
    } | {
        "names": (a, b),
        "labels": tuple(next(r["label"] for r in rows if r["variant"] == n) for n in names),
    }


def _in_order(kind: str, labels) -> list[str]:
    from clfnet.viewbins import BINS

    return [b for b in BINS[kind] if b in set(labels)]


def where(jobs, rows: list[dict], episodes_of: dict, out: Path, dataset, episodes: int, episode) -> dict:
    """The target's position error on validation and reach in the loop, per view bin
    (``clfnet.viewbins``), for both variants and their paired difference."""
    import pandas as pd

    from clfnet.viewbins import label_bins, scene_views, validation_errors

    names = list(dict.fromkeys(r["variant"] for r in rows))
    seeds = sorted({r["seed"] for r in rows})
    errors = []
    for (variant, seed, cfg), row in zip(jobs, rows, strict=True):
        cache = out / f"{variant.name}-seed{seed}" / "validation_errors.parquet"  # the folder's weights'
        if not cache.is_file():
            validation_errors(cfg, row["checkpoint"]).to_parquet(cache, index=False)
        errors.append(pd.read_parquet(cache).assign(variant=variant.name, seed=seed))
    errors = pd.concat(errors)
    keys = ["sample", "cube", "seen_left", "seen_right", "distance_m"]
    per_cube = errors.pivot_table(index=keys, columns="variant", values="error_m", aggfunc="mean").dropna()
    per_cube = per_cube.reset_index()
    bins = label_bins(per_cube.seen_left, per_cube.seen_right, per_cube.distance_m)
    validation = []
    for kind, labels in bins.items():
        for label in _in_order(kind, labels):
            part = per_cube[labels == label]
            if len(names) != 2:
                mean = low = high = math.nan
            elif len(part) < 3:  # too few cubes to resample: the interval is the mean
                mean = low = high = float((part[names[0]] - part[names[1]]).mean())
            else:
                mean, low, high = mean_interval(part[names[0]] - part[names[1]])
            validation.append(
                {"bins": kind, "bin": label, "cubes": len(part), **{n: float(part[n].mean()) for n in names}}
                | {"difference": mean, "low": low, "high": high}
            )
    first = rows[0]
    scenes = scene_views(dataset, first["scene_seed"], first["scenes"], episodes, episode)
    scene_bins = label_bins(scenes.seen_left, scenes.seen_right, scenes.distance_m)
    for kind, labels in scene_bins.items():
        scenes[kind] = labels
    loop = []
    if len(names) == 2 and all((n, s) in episodes_of for n in names for s in seeds):
        a, b = (_outcomes(episodes_of, n, seeds, "reached") for n in names)
        for kind, labels in scene_bins.items():
            for label in _in_order(kind, labels):
                mask = labels == label
                d = paired_difference(a[:, mask], b[:, mask])
                loop.append({"bins": kind, "bin": label, "scenes": int(mask.sum()), **d})
    return {"validation": validation, "loop": loop, "scenes": scenes, "names": names}
