"""The statistics of closed-loop evaluations: the summary of an evaluation's episodes (rates with
Wilson intervals, errors, why the unreached failed, the shadow figures, timing) and the paired
comparison of two evaluations of the same scenes (the exact McNemar test). ``clfnet.compare``
pairs its variants with the same counting (:func:`paired_counts`)."""

from __future__ import annotations

import math

import numpy as np

from clfnet.control.episode import EpisodeConfig
from clfnet.control.failures import ESTIMATE_MISSES, FAILURE_CLASSES, estimate_miss, failure_class


def wilson(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarise(rows: list[dict], config: EpisodeConfig) -> dict:
    """The metrics of issue 5 from per-episode rows (``EpisodeResult.summary()``)."""
    n = len(rows)
    reached = [r for r in rows if r["reached"]]
    grasped = sum(r["grasped"] for r in rows)
    steps = sum(r["steps"] for r in rows)
    timing = {k: sum(r["timing"][k] for r in rows) for k in ("render", "inference", "physics")}
    stops: dict[str, int] = {}
    for r in rows:
        stops[r["outcome"]] = stops.get(r["outcome"], 0) + 1
    failures = {k: v for k, v in stops.items() if k not in ("reached", "converged")}
    per_step_ms = {k: 1000 * v / max(steps, 1) for k, v in timing.items()}
    loop_s = sum(timing.values()) / max(steps, 1)
    return {
        "episodes": n,
        "reach_rate": len(reached) / n if n else math.nan,
        "reach_ci95": wilson(len(reached), n),
        "grasp_rate": grasped / n if n else math.nan,
        "grasp_ci95": wilson(grasped, n),
        # of the reached episodes, the fraction grasped (a grasp also follows a convergence or a time-out)
        "grasp_given_reach": sum(r["grasped"] for r in reached) / len(reached) if reached else math.nan,
        "time_to_reach_median_s": float(np.median([r["time_to_reach"] for r in reached]))
        if reached
        else None,
        "time_to_reach_mean_s": float(np.mean([r["time_to_reach"] for r in reached])) if reached else None,
        "final_position_error_median_m": float(np.median([r["position_error"] for r in rows])),
        "final_angle_error_median_deg": float(np.median([r["angle_error_deg"] for r in rows])),
        "reached_smallest_V_cube": (
            sum(r["reached_cube"] == r["smallest_V_cube"] for r in reached) / len(reached)
            if reached
            else None
        ),
        "failures": failures,
        "stops": stops,
        **_failure_summary(rows, config),
        "grasp_attempts": sum(r["grasp_attempted"] for r in rows),
        **_shadow_summary(rows),
        "control_steps": steps,
        "V_decrease_fraction": sum(r["decreasing_steps"] for r in rows) / max(steps, 1),
        "V_decrease_fraction_reached": (
            sum(r["decreasing_steps"] for r in reached) / max(sum(r["steps"] for r in reached), 1)
            if reached
            else None
        ),
        "step_ms": per_step_ms,
        "control_rate_hz": 1 / loop_s if loop_s > 0 else None,
        "control_rate_without_physics_hz": (
            1000 / (per_step_ms["render"] + per_step_ms["inference"])
            if per_step_ms["render"] + per_step_ms["inference"] > 0
            else None
        ),
    }


def _failure_summary(rows: list[dict], config: EpisodeConfig) -> dict:
    """Why the episodes that did not reach failed (``failure_class``): the counts, and per
    episode the class, how the reach ended and how far off the tool and the model's last
    estimate of its target cube were."""
    unreached = []
    for r in rows:
        if r["reached"]:
            continue
        final_m, final_deg = last_estimate_errors(r)
        unreached.append(
            {
                "index": r["index"],
                "failure": r["failure"],
                "outcome": r["outcome"],
                "position_error_m": r["position_error"],
                "angle_error_deg": r["angle_error_deg"],
                "final_estimate_error_m": final_m,
                "final_estimate_error_deg": final_deg,
            }
        )
    counts = {c: sum(u["failure"] == c for u in unreached) for c in FAILURE_CLASSES}
    misses = [
        estimate_miss(u["final_estimate_error_m"], u["final_estimate_error_deg"], config)
        for u in unreached
        if u["failure"] == "estimate"
    ]
    split = {k: misses.count(k) for k in ESTIMATE_MISSES}
    return {"failure_classes": counts, "estimate_misses": split, "unreached": unreached}


def last_estimate_errors(row: dict) -> tuple[float | None, float | None]:
    """The model's error (m, degrees) of its target cube at an episode's last step (None: no estimate)."""
    return (row["shadow_target_error_m"] or [None])[-1], (row["shadow_target_error_deg"] or [None])[-1]


def classify(config: EpisodeConfig):
    """A row's failure class (``failure_class``) under ``config``: for rows logged without one."""

    def failure_of(row: dict) -> str | None:
        return failure_class(row["outcome"], *last_estimate_errors(row), config)

    return failure_of


def _shadow_summary(rows: list[dict]) -> dict:
    """Means over every control step of every episode of the learned model's shadow metrics."""
    cosine = [c for r in rows for c in r["shadow_cosine"]]
    if not cosine:
        return {}
    descent = [d for r in rows for d in r["shadow_descent"]]
    out = {"shadow_cosine_mean": float(np.mean(cosine)), "shadow_descent_fraction": float(np.mean(descent))}
    error_m = np.array([e for r in rows for e in r["shadow_target_error_m"]], dtype=float)
    if len(error_m):
        error_deg = np.array([e for r in rows for e in r["shadow_target_error_deg"]], dtype=float)
        real = np.isfinite(error_m)
        out["shadow_phantom_target_fraction"] = float(1 - real.mean())  # heading for an absent cube
        if real.any():
            out["shadow_target_error_median_m"] = float(np.median(error_m[real]))
            out["shadow_target_error_p90_m"] = float(np.percentile(error_m[real], 90))
            out["shadow_target_error_median_deg"] = float(np.median(error_deg[real]))
        final = [r["shadow_target_error_m"][-1] for r in rows if r["shadow_target_error_m"]]
        final = np.array(final, dtype=float)
        if np.isfinite(final).any():
            out["shadow_final_target_error_median_m"] = float(np.median(final[np.isfinite(final)]))
    return out


def mcnemar_p(only_a: int, only_b: int) -> float:
    """The exact McNemar test's two-sided p-value on the discordant pairs: a binomial test of
    ``only_a`` against ``only_b`` (1 where no pair disagrees)."""
    from scipy.stats import binomtest

    return float(binomtest(only_a, only_a + only_b).pvalue) if only_a + only_b else 1.0


def paired_counts(a, b) -> dict:
    """Paired outcomes ``a`` and ``b`` (bool arrays of one shape: the same scenes, and seeds):
    how often both held, one only, neither, and the exact McNemar p on the discordant pairs."""
    x, y = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    only_a, only_b = int((x & ~y).sum()), int((~x & y).sum())
    return {
        "both": int((x & y).sum()),
        "only_a": only_a,
        "only_b": only_b,
        "neither": int((~x & ~y).sum()),
        "p": mcnemar_p(only_a, only_b),
    }


def paired(a: list[dict], b: list[dict], key: str) -> dict:
    """Two controllers on the same scenes, episode by episode: how often ``key`` (reached,
    grasped) held for both, for one only, for neither, and the exact McNemar test's two-sided
    p-value on the discordant pairs (a binomial test of ``only_a`` against ``only_b``)."""
    if [r["index"] for r in a] != [r["index"] for r in b]:
        raise ValueError("paired evaluations must hold the same episodes")
    return paired_counts([r[key] for r in a], [r[key] for r in b])
