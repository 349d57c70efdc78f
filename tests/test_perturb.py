"""The perturbation suite's world (issue 35): each factor changes what it says and nothing else,
and the oracle's outcomes under the factors that change only the images are nominal's."""

import math

import numpy as np
import pytest
from helpers import DATASET, oracle

from clfnet.control.episode import EpisodeConfig
from clfnet.control.perturb import FACTORS, Perturbation
from clfnet.control.protocol import Observation
from clfnet.control.runner import Evaluation
from clfnet.control.scenes import draw_scenario
from clfnet.sim.scene import Scene

CONFIG = EpisodeConfig(time_limit=4.0)
IMAGE_FACTORS = [name for name, f in FACTORS.items() if f.kind == "image"]


def rows(tmp_path, perturbation, episodes=3, controller=None):
    folder = tmp_path / perturbation.label
    evaluation = Evaluation(
        DATASET, episodes, folder, config=CONFIG, record=0, progress=False, perturbation=perturbation
    )
    return evaluation.run(controller or oracle()).rows


def outcome(row):
    return {k: v for k, v in row.items() if k not in ("timing", "perturbation")}


def test_the_oracles_outcomes_under_image_factors_are_nominals(tmp_path):
    nominal = rows(tmp_path, Perturbation())
    assert any(r["reached"] for r in nominal)
    for name in IMAGE_FACTORS:
        worst = Perturbation(name, FACTORS[name].severities[-1])
        perturbed = rows(tmp_path, worst)
        assert [outcome(r) for r in perturbed] == [outcome(r) for r in nominal], name
        assert all(r["perturbation"]["factor"] == name for r in perturbed)


def staged(perturbation, index=0):
    """Scene ``index`` of seed 0 drawn in the perturbation's world, staged by its disturbance."""
    scene = Scene(perturbation.world(DATASET.sim))
    scenario = draw_scenario(0, index, "heldout", scene, DATASET, CONFIG)
    disturbance = perturbation.disturbance(0, index)
    disturbance.stage(
        scene,
        0 if scenario.present[0] else int(np.flatnonzero(scenario.present)[0]),
        scenario.present,
        CONFIG,
    )
    return scene, scenario, disturbance


def rig_centre(poses):
    return (poses["left"][:3, 3] + poses["right"][:3, 3]) / 2


def angle_deg(R):
    return math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def test_the_rendered_cameras_move_and_nothing_else():
    with Scene(DATASET.sim) as nominal:
        before = {name: nominal.camera_pose(name) for name in ("left", "right")}
    for factor, severity in (("camera_pose", 1.0), ("camera_shift", 10.0), ("camera_one", 2.0)):
        scene, scenario, disturbance = staged(Perturbation(factor, severity))
        with scene:
            after = {name: scene.camera_pose(name) for name in ("left", "right")}
            moved = {name: not np.allclose(after[name], before[name]) for name in after}
            if factor == "camera_pose":
                for name in after:
                    assert angle_deg(after[name][:3, :3] @ before[name][:3, :3].T) == pytest.approx(1.0)
                np.testing.assert_allclose(rig_centre(after), rig_centre(before), atol=1e-12)
            if factor == "camera_shift":
                for name in after:
                    assert np.linalg.norm(after[name][:3, 3] - before[name][:3, 3]) == pytest.approx(0.010)
            if factor == "camera_one":
                assert moved == {"left": False, "right": True}
                assert angle_deg(after["right"][:3, :3] @ before["right"][:3, :3].T) == pytest.approx(2.0)
            else:
                assert moved == {"left": True, "right": True}
            assert len(disturbance.record["axis"]) == 3
            # The world's physics and the config's calibration are untouched.
            assert scene.config == DATASET.sim and scene.config.camera == DATASET.sim.camera


def test_table_height_and_cube_size_change_the_world_they_draw_in():
    for factor, severity in (("table_height", 20.0), ("table_height", -10.0), ("cube_size", 10.0)):
        p = Perturbation(factor, severity)
        scene, scenario, _ = staged(p)
        with scene:
            s = scene.config.scene
            if factor == "table_height":
                assert s.table_top_z == pytest.approx(DATASET.sim.scene.table_top_z + severity / 1000)
            else:
                assert s.cube_size == pytest.approx(DATASET.sim.scene.cube_size * 1.1)
            here = scenario.present
            np.testing.assert_allclose(scenario.cubes[here, 2], s.table_top_z + s.cube_size / 2, atol=1e-9)


def test_a_push_slides_the_target_by_its_distance_when_the_tool_is_halfway():
    p = Perturbation("push", 5.0)
    scene, scenario, disturbance = staged(p)
    target = disturbance.target
    with scene:
        start = scene.cube_poses()[target].copy()
        far = start[:3] + np.array([0.0, 0.0, 1.0])
        disturbance.move(scene, far, start_distance=1.0)  # the tool has not covered half: no push
        np.testing.assert_allclose(scene.cube_poses()[target], start)
        for _ in range(20):  # the tool at half the distance: the push comes and runs its course
            disturbance.move(scene, start[:3] + np.array([0.0, 0.0, 0.5]), start_distance=1.0)
        moved = scene.cube_poses()[target, :3] - start[:3]
        assert np.linalg.norm(moved) == pytest.approx(0.05, abs=1e-6)
        np.testing.assert_allclose(moved / 0.05, disturbance.record["direction"], atol=1e-6)


def test_a_slide_moves_the_target_at_its_speed_from_the_start():
    scene, scenario, disturbance = staged(Perturbation("slide", 2.0))
    with scene:
        start = scene.cube_poses()[disturbance.target, :3].copy()
        for _ in range(30):  # 1 s of control periods
            disturbance.move(scene, start, start_distance=1.0)
        moved = scene.cube_poses()[disturbance.target, :3] - start
        assert np.linalg.norm(moved) == pytest.approx(0.02, rel=1e-6)


def observation(k):
    cam = DATASET.sim.camera
    image = np.full((cam.height, cam.width, 3), 100 + k, dtype=np.uint8)
    return Observation(np.full(6, float(k)), {"left": image, "right": image}, None, None)


def test_what_the_controller_is_given():
    lag = Perturbation("latency", 2).disturbance(0, 0)
    given = [lag.observe(observation(k)).theta[0] for k in range(5)]
    assert given == [0, 0, 0, 1, 2]  # two control periods old (the first while there is none)
    # an arm held still at a calibration pose is seen as it is and is not among the delayed ones
    assert lag.observe(observation(9), still=True).theta[0] == 9
    assert lag.observe(observation(5)).theta[0] == 3
    encoders = Perturbation("encoder_noise", 0.01).disturbance(0, 0)
    noise = np.stack([encoders.observe(observation(0)).theta for _ in range(400)])
    assert noise.std() == pytest.approx(0.01, rel=0.1)
    for factor, severity in (("noise", 10.0), ("blur", 2.0), ("jpeg", 30.0)):
        obs = observation(0)
        obs.images["left"] = np.random.default_rng(0).integers(
            0, 256, obs.images["left"].shape, dtype=np.uint8
        )
        got = Perturbation(factor, severity).disturbance(0, 0).observe(obs)
        assert got.images["left"].shape == obs.images["left"].shape and got.images["left"].dtype == np.uint8
        assert not np.array_equal(got.images["left"], obs.images["left"]), factor
        np.testing.assert_array_equal(got.theta, obs.theta)
    noisy = Perturbation("noise", 10.0).disturbance(0, 0).observe(observation(0)).images["left"]
    assert (noisy.astype(float) - 100).std() == pytest.approx(10, rel=0.1)


def test_lighting_shade_and_focal_change_the_rendered_images():
    with Scene(DATASET.sim) as scene:
        nominal = scene.image("left")
    changes = (
        ("lighting", 60.0),
        ("light_intensity", 50.0),
        ("light_colour", 25.0),
        ("cube_shade", 40.0),
        ("focal", 5.0),
        ("distractors", 4.0),
    )
    for factor, severity in changes:
        scene, _, disturbance = staged(Perturbation(factor, severity))
        with scene:
            assert not np.array_equal(scene.image("left"), nominal), factor
            if factor == "lighting":
                a, b = np.asarray(DATASET.sim.render.light_direction), np.asarray(scene.light_direction)
                cos = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
                assert math.degrees(math.acos(cos)) == pytest.approx(60.0)
            if factor == "distractors":
                placed = disturbance.record["distractors"]
                assert len(placed) == 4 and placed[0]["shape"] == "box"
                assert scene.collisions() == []  # seen only: nothing to touch


def test_draws_are_the_scenes_own_and_recorded(tmp_path):
    p = Perturbation("camera_pose", 1.0)
    a, b = rows(tmp_path, p, episodes=2), rows(tmp_path / "again", p, episodes=2)
    assert [r["perturbation"] for r in a] == [r["perturbation"] for r in b]
    assert a[0]["perturbation"]["axis"] != a[1]["perturbation"]["axis"]  # each scene its own draw


@pytest.mark.parametrize(
    "factor, severity, message",
    [
        ("wind", 1.0, "unknown factor 'wind'"),
        ("camera_pose", -1.0, "outside"),
        ("noise", 1000.0, "outside"),
        ("table_height", 0.0, "severity 0 is the nominal world"),
        ("nominal", 1.0, "the nominal world has no severity"),
    ],
)
def test_bad_perturbations_are_refused_before_anything_is_written(tmp_path, factor, severity, message):
    with pytest.raises(ValueError, match=message):
        Evaluation(DATASET, 2, tmp_path / "x", perturbation=Perturbation(factor, severity)).run(oracle())
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("lockstep", [1, 2])
def test_the_open_loop_controller_looks_once(tmp_path, lockstep):
    from helpers import tiny_module

    from clfnet.control.controllers import LearnedController
    from clfnet.control.open_loop import OpenLoopController

    learned = LearnedController(tiny_module(), DATASET)
    calls, answer = [], LearnedController.answer

    def counted(lanes, observations):
        calls.append([sorted(o.images) for o in observations])
        return answer(lanes, observations)

    LearnedController.answer = staticmethod(counted)
    try:
        evaluation = Evaluation(
            DATASET,
            3,
            tmp_path / "x",
            config=EpisodeConfig(time_limit=1.0),
            record=0,
            progress=False,
            lockstep=lockstep,
        )
        result = evaluation.run(OpenLoopController(learned))
    finally:
        LearnedController.answer = staticmethod(answer)
    looks = [images for call in calls for images in call]
    assert len(looks) == 3 and all(images == ["left", "right"] for images in looks)  # once per episode
    assert all(r["steps"] > 1 for r in result.rows)  # and it went on servoing blind
    assert result.summary["controller"] == "open-loop-learned-grasp-stereo"
