"""Closed-loop episodes in the pybullet scene: reach a cube by following a cLf gradient, then grasp it.

An episode (SPEC §4):

1. A *scenario* drawn from ``(seed, index)``: the cube layout and a start configuration of the
   arm, collision-free and with the tool point in view of both cameras.
   A controller with a hand-eye calibration (``calibration_poses``) is first shown the arm held
   at each of its poses (:mod:`clfnet.control.recalibrate`), then the arm is put back at the start.
2. Reach: every control period (default 1/30 s of simulated time) the controller sees the
   observation (the stereo pair, the joint angles; the oracle also the true cube poses) and
   returns V and dV/dtheta; the arm is commanded ``-min(1/V, 1) dV`` (clipped) and the physics
   steps. The reach succeeds when the tool frame is within ``reach_position`` m and
   ``reach_angle_deg`` of a grasp frame of a present cube, and fails on a time-out, a collision
   of the robot with the table (or the floor, the wall, the pedestal, a block a cube stands on,
   itself), a joint limit, or a cube knocked over. The reach phase also ends when the servo has
   *converged* (real-robot practice, Zhuang 2019, LyRN: close the gripper when the servo settles,
   not when a 2 cm / 10 degree test passes): the commanded joint speed below ``converge_speed``
   or the controller's V below ``converge_V`` for ``converge_dwell`` s.
3. Grasp, unless the reach phase failed (a collision, a joint limit, a knocked cube): after a
   reach, a convergence or a time-out, the fingers close on the nearest present cube and the
   arm lifts the tool ``lift_height`` m; the grasp succeeds when that cube rose with the
   gripper by at least ``lift_success`` m. Reach (strict) and grasp (lifted) are reported apart.

Shadow diagnostics: a controller that carries a learned model's ``prediction`` (``V``, ``dV``
and, for the grasp head, the predicted cubes) is compared at every step with the true state the
simulator knows: the cosine of predicted and true dV, whether following it makes the true V
fall (descent), and the error of the predicted target cube (m, degrees modulo 90).

An episode is a generator (:func:`episode`): it yields each observation the controller must
answer and is sent the answer, so that one worker can step several episodes in lockstep and ask
a learned controller about all of them in one batched call (:mod:`clfnet.control.lockstep`);
:func:`run_episode` answers each observation as it comes (one episode at a time).

The scenes (step 1) are drawn by :mod:`clfnet.control.scenes`; what an episode reads of a
controller, and what it shows one, is :mod:`clfnet.control.protocol`.
"""

from __future__ import annotations

import time
from collections.abc import Generator, Iterator
from dataclasses import dataclass, field, fields

import numpy as np
import torch

from clfnet.control.barrier import guard
from clfnet.control.failures import failed, failure_class, grasp_errors, physical_failure, shadow_metrics
from clfnet.control.lift import grasp_and_lift
from clfnet.control.protocol import Answer, Controller, Observation, Scenario
from clfnet.data.config import DatasetConfig
from clfnet.lyapunov import ClfResult, cube_clf, velocity_command
from clfnet.sim.scene import Scene


@dataclass(frozen=True)
class EpisodeConfig:
    control_period: float = 1 / 30  # s of simulated time between commands
    physics_substeps: int = 8  # physics steps per control period (8 x 1/240 s)
    time_limit: float = 10.0  # s of simulated time to reach
    max_speed: float = 1.0  # rad/s per joint
    reach_position: float = 0.02  # m
    reach_angle_deg: float = 10.0
    lift_height: float = 0.10  # m the tool rises after closing
    lift_success: float = 0.05  # m the cube must rise with it
    grip_force: float = 40.0  # N per finger
    close_time: float = 0.5  # s to close the fingers
    lift_time: float = 1.0  # s to lift
    hold_time: float = 0.3  # s held at the top before the grasp is judged
    tilt_limit_deg: float = 30.0  # a cube tilted more than this is knocked over
    start_height: tuple[float, float] = (0.15, 0.40)  # tool height above the table at the start (m)
    start_elbow: tuple[float, float] = (0.5, 2.6)  # rad: bent up, as at home (pi/2), not straight
    start_border: float = 0.05  # the tool point lies this fraction of the image away from its border
    start_attempts: int = 200
    # Convergence: the largest commanded joint speed below converge_speed (rad/s), or the
    # controller's V below converge_V (5e-4: 5.6 mm across the tool axis, or 1.3 degrees), held
    # converge_dwell s; converge_dwell <= 0 turns the stop off. The oracle passes the reach test
    # at V of about 2e-3 and 0.035 rad/s (tests/test_control.py), so it still stops by reaching.
    converge_speed: float = 0.01
    converge_V: float = 5e-4
    converge_dwell: float = 0.3
    # The controller's images rendered at 1/render_scale of the cameras' resolution and each pixel
    # repeated up to it: render_scale**2 times fewer pixels for TinyRenderer to shade (its cost
    # goes with them), not the same images (``make bench-render``); 1 renders them exactly.
    render_scale: int = 1
    # The table's barrier (clfnet.control.barrier): the gripper may approach the table at most at
    # table_barrier times its clearance per second (1/s), the clearance less table_margin (m);
    # 0 turns it off (SPEC §4's plain gradient, every figure before 2026-12-24). 20, the default,
    # is the measured setting (docs/results.md): 5 also clips a learned head's own dives near the cube.
    table_barrier: float = 20.0
    table_margin: float = 0.005
    # The settle (real-robot practice, as the convergence stop): after a reach the servo goes on
    # until it converges (the test above) or for at most settle_time s, and only then do the
    # fingers close; the reach is judged where it first passed the test. 0: the fingers close at
    # the first step inside the test (every figure before 2026-12-25). The settle also ends (in
    # "contact") when the gripper's encoders show a finger pushed more than settle_contact m off
    # its opening: a finger on a cube (a neighbour, or the target's edge), where going down knocks it.
    settle_time: float = 0.0
    settle_contact: float = 0.003

    def check(self) -> None:
        if not (self.control_period > 0 and self.physics_substeps >= 1 and self.time_limit > 0):
            raise ValueError("control_period, physics_substeps and time_limit must be positive")
        if not (self.reach_position > 0 and self.reach_angle_deg > 0 and self.max_speed > 0):
            raise ValueError("reach thresholds and max_speed must be positive")
        if not 0 < self.lift_success <= self.lift_height:
            raise ValueError("lift_success must be positive and at most lift_height")
        if not (self.converge_speed >= 0 and self.converge_V >= 0):
            raise ValueError("converge_speed and converge_V must be >= 0")
        if not (isinstance(self.render_scale, int) and self.render_scale >= 1):
            raise ValueError(f"render_scale must be a positive integer, got {self.render_scale!r}")
        if not (self.table_barrier >= 0 and self.table_margin >= 0):
            raise ValueError("table_barrier (1/s) and table_margin (m) must be >= 0")
        if not (self.settle_time >= 0 and self.settle_contact > 0):
            raise ValueError("settle_time must be >= 0 s and settle_contact > 0 m")
        lo, hi = self.start_height
        if not 0 < lo <= hi:
            raise ValueError(f"start_height {self.start_height} must be a positive range")


@dataclass
class EpisodeResult:
    index: int
    # How the reach phase ended: "reached", "converged", "timeout", or a failure:
    # "collision:<what>", "joint_limit", "cube_knocked" (no grasp is attempted after a failure).
    outcome: str
    reached: bool
    grasped: bool
    grasp_attempted: bool
    time_to_reach: float | None  # s simulated
    position_error: float  # m, at the end of the reach phase, to the nearest present cube's grasp frame
    angle_error_deg: float
    reached_cube: int | None
    smallest_V_cube: int  # the cube of smallest true V at the start
    steps: int
    decreasing_steps: int  # control steps in which the true V fell
    lift: float | None  # m the reached cube rose
    # The settle after a reach (``EpisodeConfig.settle_time``): how it ended ("converged", "settled"
    # at its time limit, "contact" of a finger, or a failure as above, after which nothing is
    # grasped) and its steps.
    settle: str | None = None
    settle_steps: int = 0
    # Where the grasped cube's centroid was in the tool frame when the fingers closed (m: x across
    # the fingers, y along their closing, z along the approach, positive below the fingertips).
    close_offset_m: list[float] | None = None
    # Why a reach failed, from the true state (None when it reached): see ``failure_class``.
    failure: str | None = None
    V: list[float] = field(default_factory=list)  # true V at every control step (the settle's too)
    V_pred: list[float] = field(default_factory=list)  # the controller's V
    timing: dict[str, float] = field(default_factory=dict)  # s in total: render, inference, physics
    # Shadow diagnostics of a learned model, per control step (empty for the oracle):
    shadow_cosine: list[float] = field(default_factory=list)  # cos(predicted dV, true dV)
    shadow_descent: list[bool] = field(default_factory=list)  # true dV . predicted dV > 0
    shadow_target_error_m: list[float] = field(default_factory=list)  # predicted target cube's position
    shadow_target_error_deg: list[float] = field(default_factory=list)  # ... and yaw (mod 90) error
    perturbation: dict = field(default_factory=dict)  # the world's (clfnet.control.perturb); {} at nominal
    # At the reach's end: cameras' corrections (deg, and focal ratios: control.recalibrate), the table's
    # height (m, control.table)
    calibration_deg: list[float] = field(default_factory=list)
    calibration_focal: list[float] = field(default_factory=list)
    table_offset_m: float | None = None
    barrier_steps: int = 0  # control steps whose command the table's barrier changed
    # When recorded: per step theta, the true cubes, the predicted dV and cubes (to recompute the above).
    states: list[dict] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)  # left images, when recorded

    def summary(self) -> dict:
        """Everything but the frames, JSON-ready."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "frames"}


@dataclass
class _Trace:
    """What the reach phase records, step by step (the fields of :class:`EpisodeResult` it fills)."""

    V: list[float] = field(default_factory=list)
    V_pred: list[float] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    states: list[dict] = field(default_factory=list)
    shadow: dict[str, list] = field(
        default_factory=lambda: {"cosine": [], "descent": [], "target_error_m": [], "target_error_deg": []}
    )
    timing: dict[str, float] = field(
        default_factory=lambda: {"render": 0.0, "inference": 0.0, "physics": 0.0}
    )
    start_distance: float = 0.0  # m from the tool to the target at the start (a push's reference)
    barrier_steps: int = 0


@dataclass
class _Stop:
    """How and when the reach phase ended."""

    outcome: str
    step: int
    reached_cube: int | None = None


def episode(
    scene: Scene,
    scenario: Scenario,
    controller: Controller,
    config: EpisodeConfig,
    dataset: DatasetConfig,
    record: bool = False,
    disturbance=None,
) -> Generator[Observation, Answer, EpisodeResult]:
    """One episode from ``scenario``, as a generator: it yields each observation ``controller``
    must answer, is sent the :data:`Answer`, and returns the result. ``dataset`` gives the cLf's
    scales and the gripper opening; ``controller`` renders (its ``views``), forgets the last
    episode (``reset``) and shows its ``prediction``; it is not called here.

    The phases: start (the scene set to the scenario), reach (the servo loop until the stop test
    ends it), judge (the errors at the end of the reach), then grasp and lift unless the reach
    failed. ``record`` keeps the left image and the state of every step. ``disturbance``: a
    :class:`clfnet.control.perturb.Disturbance` (a lab unlike its config), None at nominal.
    """
    _start(scene, scenario, controller, config, dataset)
    trace = _Trace()
    if disturbance is not None:
        target = int(cube_clf(scenario.start, scenario.cubes, scenario.present, **dataset.clf_scales).target)
        disturbance.stage(scene, target, scenario.present, config)
        trace.start_distance = float(np.linalg.norm(scene.tcp_pose()[:3, 3] - scenario.cubes[target, :3]))
    if controller.calibration_poses is not None:
        yield from _calibrate(scene, scenario, controller, config, dataset, trace, disturbance)
    stop = yield from _reach(scene, scenario, controller, config, dataset, record, trace, disturbance)
    result, nearest = _judge(scene, scenario, stop, trace, config, dataset)
    result.perturbation = {} if disturbance is None else disturbance.record
    result.calibration_deg = list(controller.calibration_deg)
    result.calibration_focal = list(controller.calibration_focal)
    result.table_offset_m = controller.table_offset_m
    if result.reached and config.settle_time > 0:
        settle = yield from _reach(
            scene, scenario, controller, config, dataset, record, trace, disturbance, settle=True
        )
        result.settle, result.settle_steps = settle.outcome, settle.step
        result.grasp_attempted = not failed(settle.outcome)
    if result.grasp_attempted:
        result.close_offset_m = close_offset(scene.tcp_pose(), scene.cube_poses()[nearest])
        result.lift = grasp_and_lift(scene, nearest, config, record, trace.frames)
        result.grasped = result.lift >= config.lift_success
    return result


def close_offset(tcp: np.ndarray, cube: np.ndarray) -> list[float]:
    """The cube's centroid in the tool frame ``tcp`` (4x4), m."""
    return (tcp[:3, :3].T @ (cube[:3] - tcp[:3, 3])).tolist()


def run_episode(
    scene: Scene,
    scenario: Scenario,
    controller: Controller,
    config: EpisodeConfig,
    dataset: DatasetConfig,
    record: bool = False,
    disturbance=None,
) -> EpisodeResult:
    """One :func:`episode`, ``controller`` called on each observation as it comes."""
    steps = episode(scene, scenario, controller, config, dataset, record, disturbance)
    try:
        obs = next(steps)
        while True:
            t0 = time.perf_counter()
            V, dV = controller(obs)
            obs = steps.send((V, dV, time.perf_counter() - t0))
    except StopIteration as done:
        return done.value


def _start(
    scene: Scene, scenario: Scenario, controller, config: EpisodeConfig, dataset: DatasetConfig
) -> None:
    """The scene as the scenario says: cubes, the arm's start, the fingers open; the controller
    forgets what it saw in the last episode."""
    controller.reset()
    half_opening = dataset.sampling.half_opening
    scene.set_blocks(scenario.cubes, scenario.blocks)
    scene.set_cubes(scenario.cubes, scenario.present)
    scene.set_joints(scenario.start, half_opening)
    scene.drive_fingers(half_opening, config.grip_force)


def _calibrate(
    scene, scenario, controller, config: EpisodeConfig, dataset, trace: _Trace, disturbance
) -> Generator[Observation, Answer, None]:
    """A hand-eye calibration before the reach (:class:`clfnet.control.recalibrate.HandEye`): the
    arm held at each of the controller's calibration poses and seen there (no physics steps),
    then put back at the scenario's start."""
    t0 = time.perf_counter()
    looks = calibration_looks(
        scene, controller, scenario.present, dataset.sampling.half_opening, config.render_scale
    )
    for obs in looks:
        yield obs if disturbance is None else disturbance.observe(obs, still=True)
    scene.set_joints(scenario.start, dataset.sampling.half_opening)
    trace.timing["calibration"] = time.perf_counter() - t0


def calibration_looks(
    scene, controller: Controller, present, half_opening: float, render_scale: int = 1
) -> Iterator[Observation]:
    """The arm held at each of ``controller``'s calibration poses and seen there by its views (no
    physics steps): the looks of a hand-eye calibration, marked ``calibrating``."""
    for theta in controller.calibration_poses:
        scene.set_joints(theta, half_opening)
        images = {name: scene.image(name, render_scale) for name in controller.views}
        yield Observation(theta, images, scene.cube_poses(), present, calibrating=True)


def _reach(
    scene,
    scenario,
    controller,
    config: EpisodeConfig,
    dataset,
    record: bool,
    trace: _Trace,
    disturbance,
    settle: bool = False,
) -> Generator[Observation, Answer, _Stop]:
    """The servo loop: the stop test, then one control step, every control period (a disturbance
    moves the cube first). ``settle``: the loop after a reach, which the reach test does not end
    and ``settle_time`` does."""
    seconds = config.settle_time if settle else config.time_limit
    steps = int(round(seconds / config.control_period))
    dwell = int(round(config.converge_dwell / config.control_period)) if config.converge_dwell > 0 else 0
    settled = 0  # consecutive steps below the convergence thresholds
    for step in range(steps + 1):
        if disturbance is not None:
            disturbance.move(scene, scene.tcp_pose()[:3, 3], trace.start_distance)
        theta, cubes = scene.joint_angles(), scene.cube_poses()
        true = cube_clf(theta, cubes, scenario.present, **dataset.clf_scales)
        if not (settle and step == 0):  # the reach's last step is the settle's first
            trace.V.append(float(true.V))
        stop = _stop_test(
            scene, theta, cubes, scenario.present, config, step, steps, dwell and settled >= dwell, settle
        )
        if (
            stop is None
            and settle
            and np.abs(scene.finger_openings() - dataset.sampling.half_opening).max() > config.settle_contact
        ):
            stop = _Stop("contact", step)
        if stop is not None:
            return stop
        V, velocity = yield from _control_step(
            scene,
            controller,
            theta,
            cubes,
            scenario.present,
            true,
            config,
            dataset,
            record,
            trace,
            disturbance,
        )
        slow = velocity.abs().max() < config.converge_speed or V < config.converge_V
        settled = settled + 1 if slow else 0
    raise AssertionError("the stop test ends the loop at its last step")


def _stop_test(
    scene, theta, cubes, present, config: EpisodeConfig, step: int, steps: int, settled: bool, settle: bool
) -> _Stop | None:
    """Whether the reach phase (``settle``: the settle after it) ends at this step: reached
    (checked first; not in the settle), a failure, the time limit, or converged."""
    if not settle:
        position, angle = grasp_errors(scene.tcp_pose(), cubes, present)
        close = (position <= config.reach_position) & (angle <= config.reach_angle_deg)
        if close.any():
            return _Stop("reached", step, int(np.flatnonzero(close)[0]))
    failure = physical_failure(scene, theta, cubes, present, config)
    if failure is not None or step == steps:
        return _Stop(failure or ("settled" if settle else "timeout"), step)
    if settled:
        return _Stop("converged", step)
    return None


def _control_step(
    scene,
    controller,
    theta,
    cubes,
    present,
    true: ClfResult,
    config,
    dataset,
    record,
    trace: _Trace,
    disturbance,
) -> Generator[Observation, Answer, tuple]:
    """Render, ask for the controller's answer (yield the observation), command the arm and step
    the physics; the shadow diagnostics and (when recording) the frame and state go into
    ``trace``. Returns the controller's V and the commanded joint velocity."""
    t0 = time.perf_counter()
    images = {name: scene.image(name, config.render_scale) for name in controller.views}
    render = time.perf_counter() - t0
    obs = Observation(theta, images, cubes, present)
    V, dV, inference = yield obs if disturbance is None else disturbance.observe(obs)
    t2 = time.perf_counter()
    if record:  # not timed: the oracle renders nothing otherwise
        trace.frames.append(images["left"] if "left" in images else scene.image("left", config.render_scale))
    trace.V_pred.append(float(V))
    velocity = velocity_command(torch.tensor(max(float(V), 0.0)), torch.as_tensor(dV), config.max_speed)
    if config.table_barrier > 0:  # off the table the controller believes in: its measured offset
        table = dataset.sim.scene.table_top_z + (controller.table_offset_m or 0.0)
        velocity, changed = guard(velocity, theta, table, dataset.sampling.half_opening, config)
        trace.barrier_steps += changed
    prediction = controller.prediction
    if prediction is not None:
        for key, value in shadow_metrics(theta, true, prediction, cubes, present, dataset.clf_scales).items():
            trace.shadow[key].append(value)
        if record:
            trace.states.append(
                {
                    "theta": theta.tolist(),
                    "cubes": cubes.tolist(),
                    "dV_pred": np.asarray(prediction.dV).tolist(),
                    "cubes_pred": None if prediction.cubes is None else prediction.cubes.tolist(),
                    "present_pred": None if prediction.present is None else prediction.present.tolist(),
                }
            )
    scene.drive_arm(velocity.numpy())
    scene.step(config.physics_substeps)
    trace.timing["render"] += render
    trace.timing["inference"] += inference
    trace.timing["physics"] += time.perf_counter() - t2
    return V, velocity


def _judge(
    scene, scenario, stop: _Stop, trace: _Trace, config: EpisodeConfig, dataset
) -> tuple[EpisodeResult, int]:
    """The reach phase's result: how it ended, the errors to the reached (else the nearest) cube;
    and that cube, the one a grasp closes on."""
    present = scenario.present
    start = cube_clf(scenario.start, scenario.cubes, present, **dataset.clf_scales)
    position, angle = grasp_errors(scene.tcp_pose(), scene.cube_poses(), present)
    nearest = stop.reached_cube
    errors = trace.shadow["target_error_m"]
    final_m = errors[-1] if errors else None
    final_deg = trace.shadow["target_error_deg"][-1] if errors else None
    if nearest is None:  # the present cube closest in reach-threshold units
        nearest = int(np.argmin(position / config.reach_position + angle / config.reach_angle_deg))
    result = EpisodeResult(
        index=scenario.index,
        outcome=stop.outcome,
        reached=stop.outcome == "reached",
        grasped=False,
        grasp_attempted=not failed(stop.outcome),
        time_to_reach=stop.step * config.control_period if stop.outcome == "reached" else None,
        position_error=float(position[nearest]),
        angle_error_deg=float(angle[nearest]),
        reached_cube=stop.reached_cube,
        smallest_V_cube=int(start.target),
        steps=len(trace.V) - 1,
        decreasing_steps=int((np.diff(trace.V) < 0).sum()),
        lift=None,
        failure=failure_class(stop.outcome, final_m, final_deg, config),
        V=trace.V,
        V_pred=trace.V_pred,
        timing=trace.timing,
        shadow_cosine=trace.shadow["cosine"],
        shadow_descent=trace.shadow["descent"],
        shadow_target_error_m=trace.shadow["target_error_m"],
        shadow_target_error_deg=trace.shadow["target_error_deg"],
        barrier_steps=trace.barrier_steps,
        states=trace.states,
        frames=trace.frames,
    )
    return result, nearest
