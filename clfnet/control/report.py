"""What an evaluation shows a person: the side-by-side table of ``clfnet evaluate``, the paired
lines, ``V_t.png`` (the true V of every episode against time), ``episode_NNN.gif`` (the left
camera with V(t) beside it) and the per-episode table its MLflow run carries."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from clfnet.control.episode import EpisodeResult
from clfnet.control.stats import paired

#: Rows of the side-by-side table of ``clfnet evaluate``: (label, summary key, format).
EVALUATE_ROWS = (
    ("episodes", "episodes", "{}"),
    ("reach", "reach_rate", "{:.1%}"),
    ("reach 95% CI", "reach_ci95", "{0[0]:.1%}-{0[1]:.1%}"),
    ("grasp", "grasp_rate", "{:.1%}"),
    ("grasp 95% CI", "grasp_ci95", "{0[0]:.1%}-{0[1]:.1%}"),
    ("time to reach, median (s)", "time_to_reach_median_s", "{:.2f}"),
    ("final position error, median (m)", "final_position_error_median_m", "{:.3f}"),
    ("final angle error, median (deg)", "final_angle_error_median_deg", "{:.1f}"),
    ("reached the smallest-V cube", "reached_smallest_V_cube", "{:.1%}"),
    ("steps where the true V fell", "V_decrease_fraction", "{:.2%}"),
    ("how the reach phase ended", "stops", "{}"),
    (
        "why not reached: approach / wrong cube / estimate / stopped short",
        "failure_classes",
        "{0[approach]} / {0[wrong_cube]} / {0[estimate]} / {0[stopped_short]}",
    ),
    (
        "estimate misses, the bound broken: position / angle / both",
        "estimate_misses",
        "{0[position]} / {0[angle]} / {0[both]}",
    ),
    ("grasps attempted", "grasp_attempts", "{}"),
    ("shadow: cos(predicted dV, true dV), mean", "shadow_cosine_mean", "{:.3f}"),
    ("shadow: steps the prediction descends", "shadow_descent_fraction", "{:.1%}"),
    ("shadow: target cube error, median (m)", "shadow_target_error_median_m", "{:.3f}"),
    ("shadow: target cube error, median (deg)", "shadow_target_error_median_deg", "{:.1f}"),
    ("shadow: final target cube error, median (m)", "shadow_final_target_error_median_m", "{:.3f}"),
    (
        "render / inference / physics (ms/step)",
        "step_ms",
        "{0[render]:.1f} / {0[inference]:.1f} / {0[physics]:.1f}",
    ),
    ("control rate without physics (Hz)", "control_rate_without_physics_hz", "{:.0f}"),
)


def evaluate_table(summaries: list[dict]) -> str:
    def cell(fmt, value):
        return "-" if value is None else fmt.format(value)

    rows = [["", *[s["controller"] for s in summaries]]]
    rows += [[label, *[cell(fmt, s.get(key)) for s in summaries]] for label, key, fmt in EVALUATE_ROWS]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows)


def paired_lines(names: list[str], rows: list[list[dict]]) -> list[str]:
    """One line per pair of evaluations on the same scenes (their ``episode_rows``) and per
    outcome: the paired counts."""
    lines = []
    for i in range(len(rows)):
        for j in range(i + 1, len(rows)):
            for key in ("reached", "grasped"):
                c = paired(rows[i], rows[j], key)
                lines.append(
                    f"paired, {key}: {names[i]} only {c['only_a']}, {names[j]} only {c['only_b']}, both "
                    f"{c['both']}, neither {c['neither']} (exact McNemar p = {c['p']:.3g})"
                )
    return lines


def write_gif(path: Path, result: EpisodeResult, period: float) -> None:
    """The left camera with V(t) drawn beside it, one frame per control step (then the grasp)."""
    from PIL import Image, ImageDraw

    frames = result.frames
    if not frames:
        return
    h, w, _ = frames[0].shape
    V = np.maximum(np.asarray(result.V, dtype=float), 1e-4)
    logs = np.log10(V)
    lo, hi = min(logs.min(), -2.0), max(logs.max(), 0.5)
    pw, pad = max(w, 160), 12
    xs = pad + (pw - 2 * pad) * np.arange(len(V)) / max(len(V) - 1, 1)
    ys = pad + (h - 2 * pad) * (hi - logs) / (hi - lo)
    images = []
    for k, frame in enumerate(frames):
        canvas = Image.new("RGB", (w + pw, h), "white")
        canvas.paste(Image.fromarray(frame), (0, 0))
        draw = ImageDraw.Draw(canvas)
        draw.line([(w + pad, pad), (w + pad, h - pad), (w + pw - pad, h - pad)], fill="grey")
        draw.line([(w + x, y) for x, y in zip(xs, ys, strict=True)], fill="steelblue", width=2)
        j = min(k, len(V) - 1)
        draw.ellipse([w + xs[j] - 3, ys[j] - 3, w + xs[j] + 3, ys[j] + 3], fill="red")
        phase = "reach" if k < len(V) - 1 else ("grasp" if result.grasp_attempted else result.outcome)
        draw.text(
            (w + pad + 4, 2), f"t={min(k, len(V) - 1) * period:.2f}s V={V[j]:.3f} {phase}", fill="black"
        )
        images.append(canvas)
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 * period), loop=0)


def plot_V(path: Path, rows: list[dict], period: float, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    colours = {"reached": "tab:green", "converged": "tab:blue", "timeout": "tab:orange"}
    for r in rows:
        t = np.arange(len(r["V"])) * period
        ax.plot(t, np.maximum(r["V"], 1e-5), lw=0.8, alpha=0.6, color=colours.get(r["outcome"], "tab:red"))
    ax.set_yscale("log")
    ax.set_xlabel("time (s, simulated)")
    ax.set_ylabel("true V")
    ax.set_title(f"{title}: green reached, blue converged, orange timed out, red failed", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _finite(value):
    return value if value is None or not isinstance(value, float) or math.isfinite(value) else None


def episode_table(rows: list[dict], summary: dict, out_dir: str | Path) -> dict[str, list]:
    """One row per episode, as columns, for the evaluation run's MLflow table: the scene, how it
    ended and why, the errors, the time to reach, the model's shadow figures and the GIF."""
    out = Path(out_dir)

    def last(r, key):
        return _finite((r.get(key) or [None])[-1])

    def mean(r, key):
        values = r.get(key) or []
        return float(np.mean(values)) if values else None

    return {
        "index": [r["index"] for r in rows],
        "seed": [summary["seed"]] * len(rows),
        "scenes": [summary["scenes"]] * len(rows),
        "outcome": [r["outcome"] for r in rows],
        "failure": [r.get("failure") for r in rows],
        "reached": [r["reached"] for r in rows],
        "grasped": [r["grasped"] for r in rows],
        "position_error_m": [r["position_error"] for r in rows],
        "angle_error_deg": [r["angle_error_deg"] for r in rows],
        "time_to_reach_s": [r["time_to_reach"] for r in rows],
        "steps": [r["steps"] for r in rows],
        "final_V": [_finite(r["V"][-1]) if r["V"] else None for r in rows],
        "shadow_cosine_mean": [mean(r, "shadow_cosine") for r in rows],
        "shadow_descent_fraction": [mean(r, "shadow_descent") for r in rows],
        "final_estimate_error_m": [last(r, "shadow_target_error_m") for r in rows],
        "final_estimate_error_deg": [last(r, "shadow_target_error_deg") for r in rows],
        "gif": [
            f"episode_{r['index']:03d}.gif" if (out / f"episode_{r['index']:03d}.gif").is_file() else None
            for r in rows
        ],
    }
