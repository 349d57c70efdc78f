import numpy as np
import pytest
import torch

from clfnet import kinematics as K
from clfnet.sim.hull import convex_hull_area
from clfnet.sim.scene import Scene, SceneConfig, SimConfig


@pytest.fixture(scope="module")
def scene():
    with Scene() as s:
        yield s


def test_pybullet_tcp_link_frame_equals_dh_tool_frame(scene, rng):
    for _ in range(100):
        theta = rng.uniform(-np.pi, np.pi, 6)
        scene.set_joints(theta)
        T = scene.tcp_pose()
        expected = K.tcp_pose(torch.from_numpy(theta)).numpy()
        assert np.abs(T[:3, 3] - expected[:3, 3]).max() < 1e-5
        # Rotation error angle between the two frames.
        cos = (np.trace(T[:3, :3].T @ expected[:3, :3]) - 1) / 2
        assert np.arccos(np.clip(cos, -1, 1)) < 1e-5


def test_home_pose_is_free_and_arm_on_the_table_collides(scene):
    scene.set_cubes(np.zeros((3, 7)), [False] * 3)
    scene.set_joints(K.UR5_HOME, 0.04)
    assert scene.collisions() == []
    scene.set_joints(np.zeros(6), 0.04)  # stretched along -x at base height: above the table
    assert scene.collisions() == []
    scene.set_joints([0, 0.6, 0, 0, 0, 0], 0.04)  # the upper arm pointing down: through the table
    assert "table" in scene.collisions()


def test_velocity_motors_track_their_commands():
    # The shoulder rests on the pedestal; while they were in contact the lift and wrist joints
    # drifted at up to 0.4 rad/s against these commands (issue 5). A fresh world: no other test's
    # motor settings.
    theta = np.array([-0.71, -0.33, 0.24, -1.05, -1.65, -2.11])  # low over the table, tilted
    command = np.array([0.0, -0.2, 0.0, 0.0, 0.1, 0.0])
    with Scene() as scene:
        scene.set_cubes(np.zeros((3, 7)), [False] * 3)
        scene.set_joints(theta, 0.07)
        for _ in range(30):  # 1 s in control periods of 8 x 1/240 s
            scene.drive_arm(command)
            scene.step(8)
        moved = scene.joint_angles() - theta
    np.testing.assert_allclose(moved, command, atol=0.01)


def test_both_cameras_see_the_cubes_from_different_viewpoints(scene):
    cubes = np.array(
        [[-0.45, 0.2, -0.075, 0, 0, 0, 1], [-0.5, -0.3, -0.075, 0, 0, 0, 1], [0, 0, -10, 0, 0, 0, 1.0]]
    )
    present = np.array([True, True, False])
    scene.set_cubes(cubes, present)
    scene.set_joints(K.UR5_HOME, 0.04)
    left, seg_left = scene.render("left")
    right, seg_right = scene.render("right")
    assert left.shape == (240, 320, 3) and left.dtype == np.uint8
    assert not np.array_equal(left, right)
    vis = scene.visibility({"left": seg_left, "right": seg_right}, cubes, present)
    assert (vis[:2] > 0.8).all() and (vis[2] == 0).all()
    red_body = scene.cubes[0]
    cols_left = np.flatnonzero((seg_left == red_body).any(0)).mean()
    cols_right = np.flatnonzero((seg_right == red_body).any(0)).mean()
    assert cols_left > cols_right + 1  # disparity: the left camera sees it further right
    red = (left[..., 0] > 150) & (left[..., 1] < 80) & (left[..., 2] < 80)
    assert red[seg_left == red_body].mean() > 0.5  # the segmented pixels are the red cube's colour
    # The closed loop's image without the mask: the same pixels.
    assert np.array_equal(scene.image("left"), left) and np.array_equal(scene.image("right"), right)


def test_hidden_cube_has_zero_visibility(scene):
    # A cube under the table top is present in the state but cannot be seen.
    cubes = np.array([[-0.45, 0.2, -0.2, 0, 0, 0, 1], [0, 0, -10, 0, 0, 0, 1], [0, 0, -10, 0, 0, 0, 1.0]])
    present = np.array([True, False, False])
    scene.set_cubes(cubes, present)
    segs = {name: scene.render(name)[1] for name in ("left", "right")}
    assert (scene.visibility(segs, cubes, present) == 0).all()


def testconvex_hull_area():
    square = np.array([[0, 0], [2, 0], [2, 2], [0, 2], [1, 1], [1, 0.5]], dtype=float)
    assert convex_hull_area(square) == pytest.approx(4.0)


def test_impossible_scene_is_refused():
    with pytest.raises(ValueError, match="not on the table"):
        SimConfig(scene=SceneConfig(workspace_x=(-1.5, -0.3))).check()


def test_egl_renderer_sees_the_same_scene():
    from clfnet.sim.scene import RenderConfig

    try:
        egl = Scene(SimConfig(render=RenderConfig(renderer="egl")))
    except RuntimeError as err:
        pytest.skip(f"EGL plugin not available here: {err}")
    cubes = np.array(
        [[-0.45, 0.2, -0.075, 0, 0, 0, 1], [-0.5, -0.3, -0.075, 0, 0, 0, 1], [-0.6, 0.0, -0.075, 0, 0, 0, 1]]
    )
    segs = []
    for s in (egl, Scene()):
        s.set_cubes(cubes, [True] * 3)
        s.set_joints(K.UR5_HOME, 0.04)
        segs.append(s.render("left")[1])
        s.close()
    assert (segs[0] == segs[1]).mean() > 0.98  # same geometry, same camera


def test_an_image_rendered_at_a_lower_scale_keeps_the_cameras_size(scene):
    # EpisodeConfig.render_scale: a quarter of the pixels rendered, each repeated 2 x 2.
    scene.set_joints(K.UR5_HOME, 0.04)
    full, half = scene.image("left"), scene.image("left", scale=2)
    assert half.shape == full.shape == (240, 320, 3)
    assert np.array_equal(half[::2, ::2], half[1::2, 1::2])  # blocks of 2 x 2 equal pixels
    assert not np.array_equal(half, full)
    assert np.abs(half.astype(float) - full).mean() < 3  # the same view: a few levels of 255 apart
    with pytest.raises(ValueError, match="render scale 7 does not divide the 320x240 cameras"):
        scene.image("left", scale=7)
