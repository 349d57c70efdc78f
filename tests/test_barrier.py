"""The table's control barrier (clfnet.control.barrier): its gripper is pybullet's, its filter
the least change that keeps the clearance, and in the loop it turns the oracle's table
collisions into reaches without touching an episode it never acts in."""

import torch
from helpers import DATASET, oracle

from clfnet.control.barrier import TableBarrier, clearance, filter_velocity, gripper_points
from clfnet.control.episode import EpisodeConfig, run_episode
from clfnet.control.scenes import draw_scenario
from clfnet.sim.scene import Scene

HALF_OPENING = DATASET.sampling.half_opening
TABLE = DATASET.sim.scene.table_top_z


def test_the_barrier_s_fingertips_are_where_pybullet_puts_the_fingers():
    # The lowest finger corner by the barrier's kinematics against pybullet's distance from each
    # finger box to the table, at the starts of held-out scenes (the gripper above the table).
    points = gripper_points(HALF_OPENING)[:16]  # the two fingers' boxes
    with Scene(DATASET.sim) as scene:
        c = scene.client
        for index in range(6):
            start = draw_scenario(1, index, "heldout", scene, DATASET, EpisodeConfig()).start
            h, _ = clearance(torch.as_tensor(start), points, TABLE, margin=0.0)
            c.performCollisionDetection()
            gaps = [
                min(pt[8] for pt in c.getClosestPoints(scene.robot, scene.table, 1.0, linkIndexA=j))
                for j in scene.finger_joints
            ]
            # the soft-min lies below the lowest corner by at most 2 mm x log(16)
            assert min(gaps) - 0.006 <= h <= min(gaps) + 1e-4, (index, h, gaps)


def test_the_filter_keeps_a_safe_command_and_moves_an_unsafe_one_least():
    theta = torch.tensor([0.28, -1.2, 1.8, -2.44, -2.11, 0.23], dtype=torch.float64)  # seed 1, scene 1
    points, rate, margin = gripper_points(HALF_OPENING), 5.0, 0.005
    h, dh = clearance(theta, points, TABLE, margin)
    assert h > 0.05
    for i in range(6):  # the closed-form dh is h's gradient
        step = torch.zeros(6, dtype=torch.float64)
        step[i] = 1e-6
        up, _ = clearance(theta + step, points, TABLE, margin)
        down, _ = clearance(theta - step, points, TABLE, margin)
        assert abs(float(up - down) / 2e-6 - float(dh[i])) < 1e-5
    rising = 0.3 * dh / dh.norm()
    same, changed = filter_velocity(rising, h, dh, rate)
    assert not changed and torch.equal(same, rising)
    diving = -3 * rate * h * dh / (dh @ dh) + torch.tensor(
        [0.1, 0.0, -0.2, 0.0, 0.3, 0.0], dtype=torch.float64
    )
    assert dh @ diving < -rate * h  # faster towards the table than the barrier allows
    safe, changed = filter_velocity(diving, h, dh, rate)
    assert changed
    assert abs(float(dh @ safe + rate * h)) < 1e-9  # on the barrier's boundary, not beyond it
    moved = safe - diving  # along dh: no change the constraint did not ask for
    assert (moved - (moved @ dh) / (dh @ dh) * dh).norm() < 1e-12


def test_the_exported_barrier_filters_a_batch_as_the_loop_filters_each_command():
    # What the served controller's graph computes (clfnet.export) against the loop's one at a time.
    gen = torch.Generator().manual_seed(0)
    theta = torch.tensor([0.28, -1.2, 1.8, -2.44, -2.11, 0.23], dtype=torch.float64)
    theta = theta + 0.3 * torch.randn(16, 6, generator=gen, dtype=torch.float64)
    velocity = torch.randn(16, 6, generator=gen, dtype=torch.float64)
    barrier = TableBarrier(TABLE, HALF_OPENING, 20.0, 0.005, max_speed=1.0)
    batch = torch.export.Dim("batch", min=1, max=64)
    program = torch.export.export(barrier, (velocity, theta), dynamic_shapes=({0: batch}, {0: batch}))
    got, changed = program.module()(velocity, theta)
    assert 0 < int(changed.sum()) < 16  # some commands dive at the table, some do not
    for k in range(16):
        one, acted = barrier(velocity[k : k + 1], theta[k : k + 1])
        assert bool(acted) == bool(changed[k])
        torch.testing.assert_close(got[k], one[0], rtol=0, atol=1e-12)
        assert float(got[k].abs().max()) <= 1.0
        assert torch.equal(got[k], velocity[k].clamp(-1, 1)) != bool(acted)


def test_the_barrier_turns_the_oracle_s_table_collision_into_a_reach_and_leaves_other_episodes_alone():
    # Held-out scene 1 of seed 1: the oracle's turn towards the grasp frame sweeps the fingers
    # into the table within a few steps (docs/results.md); scene 0 never comes near it.
    plain, guarded = EpisodeConfig(table_barrier=0.0), EpisodeConfig()
    results = {}
    with Scene(DATASET.sim) as scene:
        for index in (0, 1):
            for name, config in (("plain", plain), ("guarded", guarded)):
                scenario = draw_scenario(1, index, "heldout", scene, DATASET, config)
                results[index, name] = run_episode(scene, scenario, oracle(), config, DATASET)
    hit, saved = results[1, "plain"], results[1, "guarded"]
    assert hit.outcome == "collision:table" and hit.steps < 10 and hit.barrier_steps == 0
    assert saved.outcome == "reached" and saved.grasped and saved.barrier_steps > 0
    untouched = results[0, "guarded"]
    assert untouched.barrier_steps == 0 and untouched.outcome == results[0, "plain"].outcome == "reached"
    assert untouched.V == results[0, "plain"].V  # bit for bit: the barrier never acted
