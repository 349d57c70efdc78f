"""``clfnet robustness`` (issue 35): the suite's command line, its outputs and MLflow runs, its resume."""

import csv
import re

import pytest
from cli import clfnet
from helpers import one_error_line

from clfnet.control.perturb import FACTORS
from clfnet.robustness import COLUMNS

SHORT = ("--episodes", "3", "--set", "time_limit=4", "--quiet")


def test_list_names_every_factor_with_its_unit():
    proc = clfnet("robustness", "--list")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert [line.split(" ")[0] for line in lines] == list(FACTORS)
    assert all(f"{f.unit};" in line for f, line in zip(FACTORS.values(), lines, strict=True))


def test_bad_input_is_refused_with_one_line_and_nothing_written(tmp_path):
    out = tmp_path / "suite"
    for args, message in (
        (("--factor", "wind"), "unknown factor 'wind'"),
        (("--factor", "camera_pose=-1"), "outside"),
        (("--factor", "noise=loud"), "severities must be numbers"),
        (("--factor", "nominal=1"), "nominal takes no severities"),
        (("--factor", "table_height=0"), "severity 0 is the nominal world"),
        (("--factor", "blocks=0"), "severity 0 is the nominal world"),
        (("--factor", "stack=1.5"), "not a whole number of cubes"),
        (("--factor", "distractors=1.5"), "not a whole number of objects"),
        (("--factor", "distractors=0"), "outside"),
        (("--controller", "learned"), "needs --checkpoint"),
    ):
        proc = clfnet("robustness", *args, "--out", str(out), "--no-mlflow", *SHORT)
        assert message in one_error_line(proc, "robustness"), proc.stderr
        assert not out.exists()


def test_a_suite_writes_its_table_and_runs_and_resumes_without_driving_a_cell_twice(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    out = tmp_path / "suite"
    args = (
        "robustness",
        "--factor",
        "camera_pose=1",
        "--factor",
        "push=5",
        "--out",
        str(out),
        "--tracking-uri",
        uri,
    )
    proc = clfnet(*args, *SHORT)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(
        "robustness: 1 controllers x 3 worlds = 3 cells of 3 episodes; 9 episodes left"
    )
    with (out / "rows.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == COLUMNS and len(rows) == 9
    assert [(r["factor"], r["severity"]) for r in rows[::3]] == [
        ("nominal", "0.0"),
        ("camera_pose", "1.0"),
        ("push", "5.0"),
    ]
    # The oracle reads the true state: a camera error changes nothing it does.
    by_cell = {(r["factor"], r["scene"]): r for r in rows}
    assert all(
        by_cell["camera_pose", s]["position_error_m"] == by_cell["nominal", s]["position_error_m"]
        for s in "012"
    )
    report = (out / "report.md").read_text()
    assert "| camera_pose | 1 deg |" in report and "| push | 5 cm |" in report
    # the unreached by class, the estimate misses by the bound they broke: the oracle has no estimate
    cells = [
        line for line in report.splitlines() if line.startswith(("| nominal", "| camera_pose", "| push"))
    ]
    assert len(cells) == 3 and all(re.search(r"\| \d+ / \d+ / 0 \(0, 0, 0\) / \d+ \|$", c) for c in cells)
    assert (out / "robustness.png").stat().st_size > 0

    import mlflow

    client = mlflow.MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("clfnet-evaluate").experiment_id])
    parents = [r for r in runs if r.info.run_name == "robustness"]
    assert len(parents) == 1
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parents[0].info.run_id]
    assert sorted(r.info.run_name.rsplit("-", 1)[-1] for r in children) == [
        "camera_pose=1",
        "heldout",
        "push=5",
    ]

    # An interrupted cell (its log cut to one episode) drives its two missing episodes, and only them.
    cell = out / "oracle" / "push=5" / "episodes.jsonl"
    lines = cell.read_text().splitlines(keepends=True)
    cell.write_text("".join(lines[:2]))
    others = {p: p.read_bytes() for p in out.glob("oracle/*/episodes.jsonl") if p != cell}
    proc = clfnet(*args, *SHORT)
    assert proc.returncode == 0, proc.stderr
    assert "2 episodes left" in proc.stdout.splitlines()[0]
    assert len(cell.read_text().splitlines()) == 4
    assert {p: p.read_bytes() for p in others} == others  # the finished cells were read back


def _cell(controller, factor, severity, reached):
    from clfnet.control.perturb import Perturbation
    from clfnet.robustness import Cell

    rows = [{"index": i, "reached": r, "grasped": True} for i, r in enumerate(reached)]
    return Cell(controller, Perturbation(factor, severity), {}, rows, None)


def test_two_trainings_of_one_head_are_told_apart_and_paired_scene_by_scene():
    from types import SimpleNamespace

    from clfnet.robustness import between, labels, markdown

    def head(weights):
        return SimpleNamespace(name="learned-grasp-stereo", checkpoint="last.ckpt", weights_sha256=weights)

    oracle = SimpleNamespace(name="oracle", checkpoint=None, weights_sha256=None)
    assert labels([oracle, head("9f367dea00"), head("71ed8fdf00")]) == [
        "oracle",
        "learned-grasp-stereo-9f367dea",
        "learned-grasp-stereo-71ed8fdf",
    ]
    assert labels([oracle, head("9f367dea00")]) == ["oracle", "learned-grasp-stereo"]
    with pytest.raises(ValueError, match="learned-grasp-stereo-9f367dea is given twice"):
        labels([head("9f367dea00"), head("9f367dea00")])

    # At nominal b reaches every scene where a reaches 0 and 1; with a camera error a keeps scene 0,
    # b scenes 0 and 1. b's rows come in another order: the pairing is by scene, not by position.
    cells = [
        _cell("oracle", "nominal", 0.0, [True] * 4),
        _cell("a", "nominal", 0.0, [True, True, False, False]),
        _cell("a", "camera_pose", 1.0, [True, False, False, False]),
        _cell("b", "nominal", 0.0, [True] * 4),
        _cell("b", "camera_pose", 1.0, [True, True, False, False]),
    ]
    cells[4].rows.reverse()
    pairs = between(cells)
    assert [(r["a"], r["b"], r["factor"]) for r in pairs] == [
        ("a", "b", "nominal"),
        ("a", "b", "camera_pose"),
    ]
    assert pairs[0]["reach"]["difference"] == 0.5 and (
        pairs[0]["reach"]["only_a"],
        pairs[0]["reach"]["only_b"],
    ) == (2, 0)
    assert pairs[1]["reach"]["difference"] == 0.25
    assert (pairs[1]["reach"]["only_a"], pairs[1]["reach"]["only_b"]) == (1, 0)
    assert pairs[1]["grasp"]["difference"] == 0.0
    report = markdown([], 4, 0, "heldout", pairs)
    assert "## b against a, paired" in report
    assert "| camera_pose | 1 deg | +25 (" in report and "| 1 / 0 |" in report
