"""The scripts of notebooks/ that later sessions rely on to pair against kept evaluations."""

import json
import subprocess
import sys
from pathlib import Path

from clfnet.control.episode import EpisodeResult

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def episode(index: int, reached: bool, steps: int) -> dict:
    """An episode row as ``clfnet evaluate`` writes it, with ``steps`` steps of every trace."""
    trace = [0.1 * (index + 1) + 0.01 * t for t in range(steps)]
    row = EpisodeResult(
        index=index, outcome="reached" if reached else "timeout", reached=reached, grasped=reached,
        grasp_attempted=reached, time_to_reach=1.0 if reached else None, position_error=0.01,
        angle_error_deg=3.0, reached_cube=0 if reached else None, smallest_V_cube=0, steps=steps,
        decreasing_steps=steps, lift=0.1 if reached else None, close_offset_m=[0.0, 0.001, 0.002],
        V=trace, V_pred=trace, shadow_cosine=trace, shadow_descent=[True] * steps,
        shadow_target_error_m=trace, shadow_target_error_deg=trace,
        states=[{"theta": [0.0] * 6}] * steps, timing={"render": 1.0},
    )  # fmt: skip
    return row.summary()


def run(script: str, *args) -> str:
    done = subprocess.run([sys.executable, str(NOTEBOOKS / script), *args], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_kept_rows_drop_the_traces_and_pair_as_the_full_ones(tmp_path):
    full = [episode(i, reached=i % 3 != 0, steps=40 + i) for i in range(6)]
    source = tmp_path / "cell" / "nominal" / "episodes.jsonl"
    source.parent.mkdir(parents=True)
    source.write_text("\n".join(json.dumps(r) for r in [{"controller": "learned"}, *full]) + "\n")
    kept_path = tmp_path / "kept.jsonl"
    run("keep_rows.py", str(tmp_path / "cell"), str(kept_path))

    header, *kept = map(json.loads, kept_path.read_text().splitlines())
    assert header == {"controller": "learned"}
    for row, short in zip(full, kept, strict=True):
        assert (
            short["V"] == row["V"][:1]
            and short["shadow_target_error_deg"] == row["shadow_target_error_deg"][-1:]
        )
        assert short["close_offset_m"] == row["close_offset_m"] and short["timing"] == row["timing"]
        assert {k: v for k, v in short.items() if not isinstance(v, list)} == {
            k: v for k, v in row.items() if not isinstance(v, list)
        }
        # No trace is left: every list an EpisodeResult holds is either dropped or cut to a step.
        assert all(len(v) <= 3 for v in short.values() if isinstance(v, list))
    out = run("barrier_pairs.py", "--names", "full,kept", str(tmp_path / "cell"), str(kept_path), "0")
    assert "reach 4 -> 4, grasp 4 -> 4" in out and "changed: []" in out
