import json
import math
import shutil

import numpy as np
import pytest
from cli import clfnet, start
from helpers import DATASET, above_cube, data_config, evaluate, oracle

from clfnet.control.controllers import LearnedController
from clfnet.control.episode import EpisodeConfig, run_episode
from clfnet.control.runner import episode_rows
from clfnet.control.scenes import draw_scenario
from clfnet.control.stats import wilson
from clfnet.control.tracking import EPISODES_TABLE, log_to_mlflow
from clfnet.data.config import DatasetConfig
from clfnet.sim.scene import Scene, SceneConfig, SimConfig


def test_oracle_reaches_grasps_and_v_falls_at_every_step():
    config = EpisodeConfig()
    with Scene(DATASET.sim) as scene:
        r = run_episode(scene, above_cube(), oracle(), config, DATASET)
    assert r.outcome == "reached" and r.reached_cube == 0
    assert r.position_error <= config.reach_position and r.angle_error_deg <= config.reach_angle_deg
    assert r.time_to_reach < 3.0
    assert r.decreasing_steps == r.steps > 10  # the Lyapunov check: the true V falls at every step
    assert r.V[-1] < 0.1 * r.V[0]
    assert r.grasped and r.lift >= config.lift_success


def test_a_timeout_far_above_the_cube_grasps_air_and_the_cube_stays():
    # Too little time to reach: a time-out; the grasp is still attempted, closes 0.3 m above the cube.
    config = EpisodeConfig(time_limit=0.2)
    scenario = above_cube(height=0.3)
    with Scene(DATASET.sim) as scene:
        r = run_episode(scene, scenario, oracle(), config, DATASET)
        cube_after = scene.cube_poses()[0]
    assert r.outcome == "timeout" and not r.reached and r.grasp_attempted
    assert not r.grasped and r.lift == 0.0
    assert r.steps == 6
    np.testing.assert_allclose(cube_after[:3], scenario.cubes[0, :3], atol=1e-3)


def test_the_settle_closes_the_fingers_deeper_and_the_reach_is_judged_where_it_first_passed():
    # At the first step inside the test the oracle's tool is still about 2 cm above the cube's
    # centre (the approach axis is closed last, SPEC §3): the settle servos on before the close.
    results = {}
    for settle in (0.0, 2.0):
        with Scene(DATASET.sim) as scene:
            results[settle] = run_episode(
                scene, above_cube(), oracle(), EpisodeConfig(settle_time=settle), DATASET
            )
    at_reach, settled = results[0.0], results[2.0]
    assert at_reach.outcome == settled.outcome == "reached" and at_reach.grasped and settled.grasped
    assert (at_reach.time_to_reach, at_reach.steps, at_reach.position_error) == (
        settled.time_to_reach,
        settled.steps,
        settled.position_error,
    )
    assert at_reach.settle is None and at_reach.settle_steps == 0
    assert settled.settle in ("converged", "settled") and 0 < settled.settle_steps <= 60
    assert settled.V[: settled.steps + 1] == at_reach.V  # the same reach, then the settle's own steps
    assert len(settled.V) == settled.steps + settled.settle_steps + 1
    # without a settle the fingers close where the reach test passed
    assert abs(np.linalg.norm(at_reach.close_offset_m) - at_reach.position_error) < 1e-9
    assert at_reach.close_offset_m[2] > 0.01  # the cube's centre below the fingertips
    assert settled.close_offset_m[2] < at_reach.close_offset_m[2] - 0.005


def test_a_finger_on_a_neighbour_ends_the_settle_before_the_neighbour_is_knocked():
    # A second cube 9.5 cm from the target along the fingers' closing axis, where the open
    # finger (7 cm out, 1.2 cm thick) comes down on it: the gripper's encoders see the finger
    # pushed and the fingers close there; with the stop off the settle knocks the neighbour over.
    config = EpisodeConfig(settle_time=2.0)
    with Scene(DATASET.sim) as scene:
        run_episode(scene, above_cube(), oracle(), config, DATASET)
        closing = scene.tcp_pose()[:2, 1]
    crowded = above_cube()
    crowded.cubes[1] = crowded.cubes[0]
    crowded.cubes[1, :2] += 0.095 * closing / np.linalg.norm(closing)
    crowded.present[1] = True
    results = []
    for contact in (config.settle_contact, 1.0):
        with Scene(DATASET.sim) as scene:
            results.append(
                run_episode(
                    scene, crowded, oracle(), EpisodeConfig(settle_time=2.0, settle_contact=contact), DATASET
                )
            )
    stopped, blind = results
    assert stopped.reached_cube == blind.reached_cube == 0 and stopped.reached and blind.reached
    assert stopped.settle == "contact" and stopped.settle_steps < blind.settle_steps and stopped.grasped
    assert blind.settle == "cube_knocked" and not blind.grasp_attempted and not blind.grasped


def test_failures_are_recorded_by_kind():
    config = EpisodeConfig()
    into_table = above_cube(height=-0.04, tilt=0.0)
    into_table.cubes[0, :2] += [0.0, 0.15]  # the cube is beside the tool, which is in the table
    knocked = above_cube()
    knocked.cubes[0, 3:] = [math.sin(math.pi / 8), 0, 0, math.cos(math.pi / 8)]  # tilted 45 degrees
    outcomes = []
    for scenario in (into_table, knocked):
        with Scene(DATASET.sim) as scene:
            r = run_episode(scene, scenario, oracle(), config, DATASET)
        outcomes.append((r.outcome, r.steps, r.reached))
    assert outcomes == [("collision:table", 0, False), ("cube_knocked", 0, False)]


def test_same_seed_same_scenes_and_same_oracle_result(tmp_path):
    config = EpisodeConfig(time_limit=1.5)
    a, b = (
        evaluate(
            oracle(),
            DATASET,
            episodes=3,
            out_dir=tmp_path / d,
            seed=7,
            config=config,
            record=0,
            progress=False,
        )
        for d in ("a", "b")
    )
    rows = [(tmp_path / d / "episodes.jsonl").read_text().splitlines()[1:] for d in ("a", "b")]
    strip = [[{k: v for k, v in json.loads(x).items() if k != "timing"} for x in r] for r in rows]
    assert strip[0] == strip[1]
    assert a["reach_rate"] == b["reach_rate"]
    with Scene(DATASET.sim) as scene:
        s7 = [draw_scenario(7, i, "heldout", scene, DATASET, config) for i in range(2)]
        s8 = draw_scenario(8, 0, "heldout", scene, DATASET, config)
        train = draw_scenario(7, 0, "train", scene, DATASET, config)
    assert not np.allclose(s7[0].cubes, s7[1].cubes) and not np.allclose(s7[0].cubes, s8.cubes)
    assert not np.allclose(s7[0].cubes, train.cubes)


def test_train_scenes_use_the_dataset_layouts(tiny_store, tiny_config):
    import zarr

    group = zarr.open_group(tiny_store, mode="r")
    with Scene(tiny_config.sim) as scene:
        for i in (0, 5):
            s = draw_scenario(tiny_config.seed, i, "train", scene, tiny_config, EpisodeConfig())
            np.testing.assert_array_equal(s.present, group["present"][i])
            np.testing.assert_allclose(s.cubes[s.present], group["cubes"][i][s.present], atol=1e-6)


def test_summary_resume_and_mlflow_run(tmp_path):
    config = EpisodeConfig(time_limit=1.0)
    out = tmp_path / "eval"
    evaluate(oracle(), DATASET, episodes=1, out_dir=out, seed=3, config=config, record=1, progress=False)
    first = (out / "episodes.jsonl").read_text().splitlines()
    summary = evaluate(
        oracle(), DATASET, episodes=2, out_dir=out, seed=3, config=config, record=0, progress=False
    )
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert lines[:2] == first and len(lines) == 3  # the first episode was kept, one was added
    assert summary["episodes"] == 2 and (out / "V_t.png").is_file() and (out / "episode_000.gif").is_file()
    rows = [json.loads(x) for x in lines[1:]]
    assert summary["reach_rate"] == sum(r["reached"] for r in rows) / 2
    header = json.loads(lines[0])
    assert header.pop("weights_sha256") is None  # the oracle has no weights; logs before the key lack it
    (out / "episodes.jsonl").write_text("\n".join([json.dumps(header), *lines[1:]]) + "\n")
    again = evaluate(
        oracle(), DATASET, episodes=2, out_dir=out, seed=3, config=config, record=0, progress=False
    )
    assert again["reach_rate"] == summary["reach_rate"] and len(_rows(out)) == 2  # resumed, not refused
    assert summary["control_steps"] == sum(r["steps"] for r in rows)
    with pytest.raises(ValueError, match="other settings"):
        evaluate(oracle(), DATASET, episodes=2, out_dir=out, seed=4, config=config, progress=False)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    rows = episode_rows(out)
    run_id, logged = log_to_mlflow(summary, out, uri, "abc123", rows, model_version="models:/m/1")
    import mlflow

    client = mlflow.MlflowClient(uri)
    run = client.get_run(run_id)
    assert logged and run.data.tags["clfnet.training_run_id"] == "abc123"
    assert run.data.tags["clfnet.model_version"] == "models:/m/1"
    assert run.data.metrics["reach_rate"] == summary["reach_rate"]
    assert run.data.params["controller"] == "oracle" and run.data.params["episode.time_limit"] == "1.0"
    names = {a.path for a in client.list_artifacts(run_id)}
    assert {"summary.json", "episodes.jsonl", "V_t.png", "episode_000.gif", EPISODES_TABLE} <= names
    # The per-episode table: one row per logged episode, as episodes.jsonl has it.
    table = client.load_table(run.info.experiment_id, EPISODES_TABLE, run_ids=[run_id])
    assert list(table["index"]) == [r["index"] for r in rows] == [0, 1]
    assert list(table["outcome"]) == [r["outcome"] for r in rows]
    assert list(table["reached"]) == [r["reached"] for r in rows]
    # MLflow writes a table's floats with 10 significant digits
    assert list(table["position_error_m"]) == pytest.approx([r["position_error"] for r in rows], rel=1e-9)
    assert list(table["steps"]) == [r["steps"] for r in rows] and set(table["seed"]) == {3}
    assert table["gif"][0] == "episode_000.gif" and table["gif"].isna()[1]  # recorded: the first only
    # The scene set is the run's dataset input; a rerun of the same evaluation logs nothing new.
    (scenes,) = run.inputs.dataset_inputs
    assert scenes.dataset.name == "heldout-seed3-n2" and scenes.tags[0].value == "evaluation"
    assert log_to_mlflow(summary, out, uri, "abc123", rows) == (run_id, False)
    assert len(client.search_runs([run.info.experiment_id])) == 1
    other = tmp_path / "other"  # the same scenes evaluated into another folder: a new run, the same input
    shutil.copytree(out, other)
    other_id, logged = log_to_mlflow(summary, other, uri, None, rows)
    assert logged and other_id != run_id
    assert client.get_run(other_id).inputs.dataset_inputs[0].dataset.digest == scenes.dataset.digest


def test_the_summary_counts_grasps_after_every_kind_of_stop():
    from clfnet.control.stats import classify, summarise
    from clfnet.migrations import episode_row

    def row(index, outcome, grasped):  # a row as logged before the shadow and failure fields
        reached = outcome == "reached"
        return {
            "index": index,
            "reached": reached,
            "grasped": grasped,
            "outcome": outcome,
            "steps": 10,
            "decreasing_steps": 9,
            "timing": {"render": 0.1, "inference": 0.1, "physics": 0.1},
            "time_to_reach": 1.0 if reached else None,
            "position_error": 0.01,
            "angle_error_deg": 1.0,
            "reached_cube": 0,
            "smallest_V_cube": 0,
            "grasp_attempted": True,
        }

    stops = [("reached", True), ("reached", False), ("converged", True), ("timeout", True)]
    rows = [episode_row(row(i, *stop), classify(EpisodeConfig())) for i, stop in enumerate(stops)]
    summary = summarise(rows, EpisodeConfig())
    assert summary["grasp_rate"] == 0.75 and summary["reach_rate"] == 0.5
    assert summary["grasp_given_reach"] == 0.5  # of the reached episodes; not grasps / reaches (1.5)
    assert summary["stops"] == {"reached": 2, "converged": 1, "timeout": 1}
    assert summary["failures"] == {"timeout": 1}
    # Rows without a model's estimate (logged before failure classes existed, or the oracle's)
    assert summary["failure_classes"] == {"approach": 0, "wrong_cube": 0, "estimate": 0, "stopped_short": 2}
    assert [u["index"] for u in summary["unreached"]] == [2, 3]


def test_the_yaw_seen_from_afar_is_held_while_the_tool_is_near():
    import torch

    from clfnet.control.fusion import YawHold
    from clfnet.models.yaw import yaw_from_code

    def code(*degrees):  # the yaw code (cos 4 psi, sin 4 psi) of each cube's yaw
        angles = torch.deg2rad(torch.tensor(degrees, dtype=torch.float64)) * 4
        return torch.stack([angles.cos(), angles.sin()], dim=-1)

    def yaws(c):
        return torch.rad2deg(yaw_from_code(c)).tolist()

    hold = YawHold(far_m=0.15)
    far, near = torch.tensor([0.5, 0.5, 0.05]), torch.tensor([0.05, 0.5, 0.05])
    assert yaws(hold(code(10.0, 30.0, 5.0), far)) == pytest.approx([10.0, 30.0, 5.0])
    # from afar, the mean; cube 2, never seen from afar (its distance is near), this step's own
    assert yaws(hold(code(20.0, 40.0, 7.0), far)) == pytest.approx([15.0, 35.0, 7.0])
    hold.reset()
    hold(code(10.0, 40.0, 5.0), far)
    hold(code(20.0, -40.0, 5.0), far)  # 40 and -40 are 10 degrees apart: a circular mean, 45
    assert abs(yaws(hold.code)[1]) == pytest.approx(45.0)
    # the tool near cube 0: its estimate of 40 degrees is not taken, the far ones are kept
    assert yaws(hold(code(40.0, -40.0, 30.0), near))[0] == pytest.approx(15.0)
    assert yaws(hold(code(40.0, -40.0, 31.0), near))[2] == pytest.approx(31.0)
    hold.reset()
    assert yaws(hold(code(40.0, 1.0, 2.0), near)) == pytest.approx([40.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="positive distance"):
        YawHold(far_m=-0.1)


def test_a_cube_the_episode_saw_stays_present_when_one_step_says_it_is_gone():
    import torch

    from clfnet.control.fusion import PresenceHold
    from clfnet.models.grasp import predicted_present

    hold = PresenceHold()
    assert hold(torch.tensor([4.0, -3.0, 2.0])).tolist() == [4.0, -3.0, 2.0]  # one step: its own
    # cube 0 straddled by the fingers: this step says absent, the episode says present; cube 2's
    # mean falls below zero with it, and cube 1 (never seen) stays absent
    held = hold(torch.tensor([-2.0, -3.0, -4.0]))
    assert held.tolist() == [1.0, -3.0, -1.0]
    assert predicted_present(held[None]).tolist() == [[True, False, False]]
    hold.reset()
    assert hold(torch.tensor([-2.0, 1.0, 0.5])).tolist() == [-2.0, 1.0, 0.5]


def test_wilson_interval():
    lo, hi = wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    assert wilson(0, 10) == (0.0, pytest.approx(0.2775, abs=1e-4))
    assert wilson(10, 10) == (pytest.approx(0.7225, abs=1e-4), pytest.approx(1.0))


def test_learned_controller_runs_end_to_end(tiny_checkpoint, tiny_config, tmp_path):
    controller = LearnedController.load(tiny_checkpoint.last_checkpoint, mode="stereo")
    assert controller.views == ("left", "right") and controller.augment.size == 32
    assert controller.dataset == tiny_config  # the checkpoint knows the scene it was trained in
    assert controller.training_run_id == tiny_checkpoint.run_id
    config = EpisodeConfig(time_limit=0.3)
    summary = evaluate(
        controller, controller.dataset, episodes=1, out_dir=tmp_path, config=config, progress=False
    )
    assert summary["controller"] == "learned-thesis-stereo" and summary["control_steps"] > 0
    assert summary["step_ms"]["render"] > 0 and summary["step_ms"]["inference"] > 0
    row = json.loads((tmp_path / "episodes.jsonl").read_text().splitlines()[1])
    assert len(row["V_pred"]) == row["steps"] and all(math.isfinite(v) for v in row["V_pred"])


def test_a_checkpoint_from_before_the_approach_scale_is_evaluated_on_its_isotropic_cLf(
    tiny_checkpoint, tmp_path
):
    import torch

    ckpt = torch.load(tiny_checkpoint.last_checkpoint, map_location="cpu", weights_only=False)
    del ckpt["hyper_parameters"]["dataset"]["approach_scale"]
    old = tmp_path / "old.ckpt"
    torch.save(ckpt, old)
    dataset = LearnedController.load(old).dataset
    assert dataset.approach_scale == dataset.position_scale != DatasetConfig(samples=1).approach_scale


def run_cli(*args, cwd=None):
    return clfnet("evaluate", *args, cwd=cwd, timeout=120)  # forked from preloaded modules (tests/cli.py)


def test_bad_evaluation_inputs_fail_clearly(tiny_checkpoint, tmp_path):
    cases = [
        (
            ["--controller", "learned", "--checkpoint", tiny_checkpoint.last_checkpoint, "--mode", "mono"],
            "stereo checkpoint; a mono model",
        ),
        (["--controller", "learned", "--checkpoint", str(tmp_path / "missing.ckpt")], "no checkpoint at"),
        (["--controller", "learned"], "needs --checkpoint"),
        (["--episodes", "0"], "at least 1"),
        (["--set", "time_limt=3"], "unknown key"),
        (["--set", "settle_time=-1"], "settle_time must be >= 0"),
        (
            ["--controller", "learned", "--checkpoint", tiny_checkpoint.last_checkpoint, "--yaw", "far"],
            "--yaw far needs a grasp head",
        ),
        (
            ["--controller", "learned", "--checkpoint", tiny_checkpoint.last_checkpoint, "--yaw-far", "0.2"],
            "--yaw-far goes with --yaw far",
        ),
        (
            ["--controller", "learned", "--checkpoint", tiny_checkpoint.last_checkpoint, "--table-bias", "2"],
            "--table-bias goes with --geometry fitted or per-cube",
        ),
    ]
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint")
    cases.append((["--controller", "learned", "--checkpoint", str(junk)], "not a readable clfnet checkpoint"))
    for args, message in cases:
        result = run_cli(*args, "--no-mlflow", "--out", str(tmp_path / "out"))
        assert result.returncode == 2, (args, result.stderr)
        assert message in result.stderr, (args, result.stderr)
    assert not (tmp_path / "out").exists()


def test_cubes_that_cannot_be_placed_fail_before_anything_is_written(tmp_path):
    cramped = DatasetConfig(
        samples=1,
        sim=SimConfig(scene=SceneConfig(workspace_x=(-0.5, -0.44), workspace_y=(0.0, 0.06))),
    )
    cramped = DatasetConfig.from_dict({**cramped.to_dict(), "sampling": {"p_present": 1.0}})
    with pytest.raises(ValueError, match="cannot place 3 cubes"):
        evaluate(oracle(), cramped, episodes=2, out_dir=tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def _rows(out):
    """The episodes of an evaluation folder without their wall-clock timing."""
    lines = (out / "episodes.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(x).items() if k != "timing"} for x in lines[1:]]


def test_a_line_cut_by_an_interruption_is_run_again_not_glued_on(tmp_path):
    config = EpisodeConfig(time_limit=1.0)

    def run(out, episodes):
        return evaluate(
            oracle(),
            DATASET,
            episodes=episodes,
            out_dir=out,
            config=config,
            record=0,
            progress=False,
        )

    run(tmp_path / "whole", 3)
    run(tmp_path / "cut", 2)
    log = tmp_path / "cut" / "episodes.jsonl"
    log.write_bytes(log.read_bytes()[:-25])  # the second episode's row, cut mid-line
    summary = run(tmp_path / "cut", 3)
    assert log.read_text().endswith("\n") and len(log.read_text().splitlines()) == 4  # header + 3
    assert _rows(tmp_path / "cut") == _rows(tmp_path / "whole") and summary["episodes"] == 3
    run(tmp_path / "cut", 3)  # and a later resume finds three whole rows, adding none
    assert _rows(tmp_path / "cut") == _rows(tmp_path / "whole")


def test_worker_processes_run_the_same_episodes_and_resume_the_missing_ones(tmp_path, tiny_checkpoint):
    def run(out, workers, controller=None, episodes=3, time_limit=1.0):
        controller = controller or oracle()
        return evaluate(
            controller,
            getattr(controller, "dataset", None) or DATASET,
            episodes=episodes,
            out_dir=tmp_path / out,
            seed=5,
            config=EpisodeConfig(time_limit=time_limit),
            record=1,
            progress=False,
            workers=workers,
        )

    def in_order(out):
        return sorted(_rows(tmp_path / out), key=lambda row: row["index"])

    one, two = run("one", 1), run("two", 2)
    assert in_order("two") == in_order("one") and [r["index"] for r in in_order("two")] == [0, 1, 2]
    assert (tmp_path / "two" / "episode_000.gif").is_file() and not (
        tmp_path / "two" / "episode_001.gif"
    ).exists()
    same = (
        "reach_rate",
        "grasp_rate",
        "control_steps",
        "V_decrease_fraction",
        "final_position_error_median_m",
    )
    assert [two[k] for k in same] == [one[k] for k in same]
    # A log whose rows finished out of order, one of them lost: only that one runs again.
    log = tmp_path / "two" / "episodes.jsonl"
    header, *rows = log.read_text().splitlines()
    kept = sorted((r for r in rows if json.loads(r)["index"] != 1), key=lambda r: -json.loads(r)["index"])
    log.write_text("\n".join([header, *kept]) + "\n")
    assert [json.loads(r)["index"] for r in log.read_text().splitlines()[1:]] == [2, 0]
    again = run("two", 2)
    assert [json.loads(r)["index"] for r in log.read_text().splitlines()[1:]] == [2, 0, 1]
    assert in_order("two") == in_order("one") and [again[k] for k in same] == [one[k] for k in same]
    assert run("two", 2, episodes=2)["episodes"] == 2  # fewer episodes: the first ones, in index order
    # A trained model crosses into the workers (pickled) and gives what it gives in this process.
    learned = LearnedController.load(tiny_checkpoint.last_checkpoint)
    run("learned-1", 1, learned, episodes=2, time_limit=0.2)
    run("learned-2", 2, learned, episodes=2, time_limit=0.2)
    a, b = in_order("learned-1"), in_order("learned-2")
    assert [r["index"] for r in b] == [0, 1] and [r["steps"] for r in a] == [r["steps"] for r in b]
    np.testing.assert_allclose([r["V_pred"] for r in b], [r["V_pred"] for r in a], rtol=1e-4)
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        run("bad", 0)
    assert not (tmp_path / "bad").exists()


@pytest.mark.slow
def test_an_evaluation_killed_mid_run_resumes_to_the_same_episodes(tmp_path):
    import os
    import signal
    import time

    def command(out):  # forked (tests/cli.py)
        args = "evaluate --controller oracle --episodes 4 --record 0 --no-mlflow --quiet --set time_limit=1.0"
        return [*args.split(), "--out", out]

    assert clfnet(*command(tmp_path / "whole")).returncode == 0
    proc = start(*command(tmp_path / "killed"))

    def log(out):  # --out holds one folder per controller
        return next(out.glob("*/episodes.jsonl"), None)

    def lines(out):
        return log(out).read_text().splitlines()

    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (
        log(tmp_path / "killed") and len(lines(tmp_path / "killed")) >= 3
    ):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert 3 <= len(lines(tmp_path / "killed")) < 5, "the kill should land part-way"
    assert clfnet(*command(tmp_path / "killed")).returncode == 0
    assert _rows(log(tmp_path / "killed").parent) == _rows(log(tmp_path / "whole").parent)


def _children(pid: int) -> set[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    import pathlib

    out = set()
    for stat in pathlib.Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # ended while read
            continue
        if int(fields[1]) == pid:
            out.add(int(stat.parent.name))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("lockstep", [1, 2])
def test_a_terminated_evaluation_stops_its_workers(tmp_path, lockstep):
    import os
    import signal
    import time

    args = "evaluate --controller oracle --episodes 12 --record 0 --no-mlflow --quiet --workers 2"
    proc = start(*args.split(), "--lockstep", str(lockstep), "--out", tmp_path / "out")
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not next((tmp_path / "out").glob("*/episodes.jsonl"), None):
        time.sleep(0.1)
    time.sleep(3)  # the workers have started their episodes
    workers = _children(proc.pid) - {proc.pid}
    assert len(workers) >= 2, workers  # the two workers (and multiprocessing's resource tracker)
    os.kill(proc.pid, signal.SIGTERM)
    assert proc.wait(timeout=60) == 130
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and any(os.path.exists(f"/proc/{pid}") for pid in workers):
        time.sleep(0.1)
    alive = [pid for pid in workers if os.path.exists(f"/proc/{pid}")]
    assert not alive, f"workers {alive} outlived their evaluation"


def test_evaluating_rewritten_weights_under_the_same_path_is_refused(tiny_checkpoint, tmp_path):
    import shutil

    import torch

    path = tmp_path / "last.ckpt"
    shutil.copy(tiny_checkpoint.last_checkpoint, path)
    same = LearnedController.load(tiny_checkpoint.last_checkpoint)
    controller = LearnedController.load(path)
    assert controller.weights_sha256 == same.weights_sha256  # the weights, not where they are
    config = EpisodeConfig(time_limit=0.2)
    out = tmp_path / "eval"
    evaluate(controller, controller.dataset, episodes=1, out_dir=out, config=config, record=0, progress=False)
    ckpt = torch.load(path, weights_only=True)
    name = next(k for k, v in ckpt["state_dict"].items() if v.is_floating_point())
    ckpt["state_dict"][name] = ckpt["state_dict"][name] + 1.0  # as a resumed training rewrites last.ckpt
    torch.save(ckpt, path)
    retrained = LearnedController.load(path)
    assert retrained.weights_sha256 != controller.weights_sha256
    with pytest.raises(ValueError, match="other weights"):
        evaluate(
            retrained, retrained.dataset, episodes=2, out_dir=out, config=config, record=0, progress=False
        )


def test_the_loop_feeds_the_network_exactly_what_validation_does(tiny_checkpoint, tiny_store):
    import torch
    import zarr

    from clfnet.control.protocol import Observation
    from clfnet.data.datamodule import ClfDataModule

    controller = LearnedController.load(tiny_checkpoint.last_checkpoint)
    datamodule = ClfDataModule(data_config(tiny_store, batch_size=1))  # the checkpoint's data config
    datamodule.setup("fit")
    batch = datamodule.on_after_batch_transfer(next(iter(datamodule.val_dataloader())), 0)
    with torch.inference_mode():
        expected, _ = controller.module(batch["images"], batch["joints"])
    group = zarr.open_group(tiny_store, mode="r")
    i = int(batch["index"][0])
    obs = Observation(
        theta=group["joints"][i],
        images={v: group[v][i] for v in ("left", "right")},
        cubes=group["cubes"][i],
        present=group["present"][i],
    )
    V, dV = controller(obs)  # the rendered pair as the loop gets it: uint8 (H, W, 3) per camera
    assert V == pytest.approx(float(expected[0, 0, 0]), rel=1e-6, abs=1e-6)
    np.testing.assert_allclose(dV, expected[0, 0, 1:].double().numpy(), rtol=1e-5, atol=1e-6)
