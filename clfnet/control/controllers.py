"""Controllers for closed-loop episodes: each returns V and dV/dtheta for an observation.

``OracleController`` differentiates the true cLf of the true state (``clfnet.lyapunov``): the
upper bound. ``LearnedController`` runs a trained checkpoint (either head, either pooling, images
or the true state) on the rendered images and the joint angles, exactly as in validation
(deterministic pad-and-resize, then the network); the grasp head's min runs over the cubes it
predicts present. ``TeacherForced`` lets the oracle drive while the learned model only predicts:
its shadow diagnostics are the model's accuracy on the oracle's own trajectories, which tells
on-distribution error apart from the drift that compounds when the model drives. The open-loop
controller, which looks once and then servoes blind, is :mod:`clfnet.control.open_loop`.

A learned controller can also pool its cube estimates over the episode (``fused``,
:mod:`clfnet.control.fusion`), correct its cameras from the tool it sees (``recalibrated``,
:mod:`clfnet.control.recalibrate`) and place its cubes by another geometry (``with_geometry``).
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch

from clfnet.control.episode import calibration_looks
from clfnet.control.fusion import CubeFusion, FusionConfig, PresenceHold, YawHold, hold_presences, hold_yaws
from clfnet.control.protocol import Observation, Prediction
from clfnet.control.recalibrate import HandEye, Recalibration, calibration_poses
from clfnet.control.table import TableFit
from clfnet.data.augment import AugmentConfig, prepare_images
from clfnet.data.config import DatasetConfig
from clfnet.kinematics import joint_descriptor, tcp_pose
from clfnet.lit.checkpoints import weights_sha256
from clfnet.lyapunov import cube_clf
from clfnet.models.geometry import FITTED
from clfnet.sim.scene import views_of


class OracleController:
    """The exact cLf of the true state (a :class:`~clfnet.control.protocol.Controller`)."""

    name = "oracle"
    views: tuple[str, ...] = ()
    prediction = None
    checkpoint = weights_sha256 = training_run_id = model_version = runtime = None
    calibration_deg: list[float] = []  # it corrects no camera
    calibration_focal: list[float] = []  # nor fits a focal length
    calibration_poses = None  # and asks to see no calibration pose
    table_offset_m: float | None = None  # and measures no table

    def reset(self) -> None:
        """Nothing to forget: it keeps no state."""

    def __init__(self, *, position_scale: float, approach_scale: float):
        """The scales of the dataset whose scenes it drives (``DatasetConfig.clf_scales``)."""
        self.clf_scales = {"position_scale": position_scale, "approach_scale": approach_scale}

    def __call__(self, obs: Observation) -> tuple[float, np.ndarray]:
        r = cube_clf(obs.theta, obs.cubes, obs.present, **self.clf_scales)
        return float(r.V), r.dV.numpy()

    def lanes(self, k: int) -> list[OracleController]:
        return [self] * k  # it keeps no state

    @staticmethod
    def answer(lanes, observations) -> list[tuple[float, np.ndarray]]:
        return [lane(obs) for lane, obs in zip(lanes, observations, strict=True)]


class LearnedController:
    """A trained ``ClfLitModule`` in the loop; ``dataset`` is the config it was trained on.
    ``runtime``: its network in eager PyTorch (the reference) or in ONNX Runtime on the CPU
    (:mod:`clfnet.models.onnx_runtime`); the exact cLf runs in PyTorch either way."""

    def __init__(
        self,
        module,
        dataset: DatasetConfig | None = None,
        device: str = "cpu",
        checkpoint=None,
        runtime: str = "eager",
    ):
        from clfnet.models.onnx_runtime import RUNTIMES, OnnxRuntimeNetwork

        if runtime not in RUNTIMES:
            raise ValueError(f"runtime must be one of {RUNTIMES}, got {runtime!r}")
        if runtime == "onnxruntime" and device != "cpu":
            raise ValueError(f"runtime onnxruntime runs on the CPU; give --device cpu, not {device!r}")
        self.device = torch.device(device)
        self.module = module.eval().to(self.device)
        self.weights_sha256 = weights_sha256(module.state_dict())  # what it is, wherever it was saved
        hp = module.hparams
        self.mode = hp["mode"]
        self.head, self.pool, self.perception = hp["head"], hp["pool"], hp["perception"]
        self.name = f"learned-{self.head}-{self.mode}" + (
            "-true_state" if self.perception == "true_state" else ""
        )
        self.views = views_of(self.mode)
        if self.perception == "true_state":
            self.views = ()
        self.augment = AugmentConfig(size=int(hp["image_size"]))
        self.dataset = dataset
        self.checkpoint = checkpoint
        self.training_run_id = None
        self.model_version: str | None = None  # models:/NAME/VERSION when loaded by that name
        self.runtime = runtime
        if runtime == "onnxruntime":  # on a copy: the caller's module stays as it was
            self.module = copy.deepcopy(self.module)
            views = len(views_of(self.mode))
            self.module.model = OnnxRuntimeNetwork(module.model, self.head, views, self.augment.size)
        self.prediction: Prediction | None = None
        self.fusion: CubeFusion | None = None
        self.yaw_hold: YawHold | None = None  # each cube's yaw as seen from afar (holding_yaw)
        self.presence_hold: PresenceHold | None = None  # the episode's presence (holding_presence)
        self.recalibration: Recalibration | HandEye | None = None
        self.calibration_poses: np.ndarray | None = None  # (K, 6) with a hand-eye calibration
        self.geometry = "plane"  # where its cubes' positions come from (clfnet.models.grasp.GEOMETRIES)
        self.table: TableFit | None = None  # the table's height measured over each episode (fitted)

    def fused(self, config: FusionConfig | None) -> LearnedController:
        """This controller with its cube estimates fused over each episode (``config``), or
        not (None). The weights are shared. Only a grasp head with images has estimates to fuse."""
        other = copy.copy(self)
        other.fusion = None
        if config is not None:
            if self.head != "grasp" or self.perception != "images":
                raise ValueError(
                    f"fusion needs a grasp head that sees images; {self.name} has no cube estimates"
                )
            g = self.module.model.geometry
            other.fusion = CubeFusion(config, (g.half_x, g.half_y))
            other.name = f"{self.name}-fused"
        return other

    def holding_yaw(self, yaw: str, far_m: float | None = None) -> LearnedController:
        """This controller with each cube's yaw this step's (``step``) or held from the steps when
        the tool was far from it (``far``, :class:`~clfnet.control.fusion.YawHold`; ``far_m`` its
        distance). The weights are shared. Only a grasp head with images estimates a yaw."""
        if yaw == "step":
            return self
        if yaw != "far":
            raise ValueError(f"--yaw must be step or far, got {yaw!r}")
        if self.head != "grasp" or self.perception != "images":
            raise ValueError(f"--yaw far needs a grasp head that sees images; {self.name} estimates no yaw")
        other = copy.copy(self)
        other.yaw_hold = YawHold() if far_m is None else YawHold(far_m)
        other.name = f"{self.name}-far-yaw"
        return other

    def holding_presence(self, presence: str) -> LearnedController:
        """This controller with its cLf over the cubes this step's presence logits say are on the
        table (``step``) or those whose mean logit over the episode is positive (``episode``,
        :class:`~clfnet.control.fusion.PresenceHold`). The weights are shared. Only a grasp head
        with images estimates presence."""
        if presence == "step":
            return self
        if presence != "episode":
            raise ValueError(f"--presence must be step or episode, got {presence!r}")
        if self.head != "grasp" or self.perception != "images":
            raise ValueError(
                f"--presence episode needs a grasp head that sees images; {self.name} has no logits"
            )
        other = copy.copy(self)
        other.presence_hold = PresenceHold()
        other.name = f"{self.name}-episode-presence"
        return other

    def recalibrated(self, calibration: str = "tool") -> LearnedController:
        """This controller correcting each camera's calibration from the tool it sees: ``tool``,
        over each episode's steps (:class:`~clfnet.control.recalibrate.Recalibration`);
        ``hand-eye``, once before each episode from the arm held at fixed poses
        (:class:`~clfnet.control.recalibrate.HandEye`), ``hand-eye-twin`` relative to the same in
        the twin, ``hand-eye-focal`` with each camera's focal length fitted too. The weights are shared. Only a grasp head
        trained with ``model.tool_keypoint`` finds the tool."""
        if not self.module.hparams.get("tool_keypoint"):
            raise ValueError(
                f"--calibration {calibration} needs a grasp head trained with model.tool_keypoint=true "
                f"(configs/learn-grasp-tool.yaml); {self.name} has no tool keypoint"
            )
        other = copy.copy(self)
        if calibration == "tool":
            other.recalibration = Recalibration(len(self.views))
            other.name = f"{self.name}-recalibrated"
        else:  # the poses are drawn in the scene it was trained for: its calibrated cameras see them
            cameras = None
            if calibration == "hand-eye-focal":  # the calibrated cameras' world-from-camera rotations
                rotations = self.module.model.geometry.camera_rotations[: len(self.views)]
                cameras = torch.tensor(rotations, dtype=torch.float64).reshape(-1, 3, 3)
            other.recalibration = HandEye(len(self.views), cameras=cameras)
            other.calibration_poses = calibration_poses(self.dataset or DatasetConfig(samples=1))
            other.name = f"{self.name}-{calibration}"
        if calibration == "hand-eye-twin":
            other.recalibration = HandEye(len(self.views), other._twin_calibration())
        return other

    def _twin_calibration(self) -> torch.Tensor:
        """This hand-eye controller's calibration ``(V, 3, 3)`` in the simulated twin of its
        training scene, where the cameras are exactly where its config says (no cubes on the
        table; full-resolution renders, as an episode's by default): what it turns there is the
        head's own bias at its poses."""
        from clfnet.sim.scene import Scene

        lane, dataset = self.lanes(1)[0], self.dataset or DatasetConfig(samples=1)
        with Scene(dataset.sim) as scene:
            for obs in calibration_looks(scene, self, np.zeros(3, bool), dataset.sampling.half_opening):
                lane(obs)
        return lane.recalibration.corrections

    def with_geometry(self, geometry: str, table_bias_m: float = 0.0) -> LearnedController:
        """This controller placing its cubes by ``geometry`` (:data:`clfnet.models.grasp.GEOMETRIES`);
        the weights are shared. ``triangulated``: where the two views' refined rays pass closest,
        no table plane and no MLP correction; ``fitted``: the plane's, at the table height the
        pair measures over each episode (:mod:`clfnet.control.table`); ``per-cube``: the same at
        each cube's own measured height where it stands off the table; these two subtract
        ``table_bias_m``, the head's own reading of a calibrated table, from every height
        (:class:`~clfnet.control.table.TableFit`). All need a stereo grasp head with keypoints
        (issue 36)."""
        if geometry == "plane":
            return self
        if self.head != "grasp" or self.pool != "spatial_softmax" or self.perception != "images":
            raise ValueError(f"--geometry {geometry} needs a grasp head with keypoints; {self.name} has none")
        if len(self.views) != 2:
            raise ValueError(f"--geometry {geometry} needs two views; {self.name} has one")
        if self.fusion is not None or self.recalibration is not None:
            raise ValueError(f"--geometry {geometry} is not built with --fusion or --calibration tool")
        other = copy.copy(self)
        other.geometry = geometry
        other.table = TableFit(bias=table_bias_m) if geometry in FITTED else None
        other.name = f"{self.name}-{geometry}"
        if other.table is not None and table_bias_m:
            other.name += f"-bias{1000 * table_bias_m:+g}mm"
        return other

    @property
    def calibration_deg(self) -> list[float]:
        """Each camera's correction this episode, in degrees ([] unless it recalibrates)."""
        return [] if self.recalibration is None else self.recalibration.angles_deg

    @property
    def calibration_focal(self) -> list[float]:
        """Each camera's fitted focal length over the config's ([] unless ``hand-eye-focal``)."""
        fitted = isinstance(self.recalibration, HandEye) and self.recalibration.cameras is not None
        return self.recalibration.focal_ratios if fitted else []

    @property
    def table_offset_m(self) -> float | None:
        """The table's height above the config's as the pair measured it this episode (m; None
        unless it fits the table, or before a cube was seen)."""
        return None if self.table is None else self.table.measured

    def reset(self) -> None:
        for pooled in (self.fusion, self.yaw_hold, self.presence_hold):
            if pooled is not None:
                pooled.reset()
        if self.recalibration is not None:
            self.recalibration.reset()
        if self.table is not None:
            self.table.reset()

    @classmethod
    def load(
        cls, checkpoint: str | Path, device: str = "cpu", mode: str | None = None, runtime: str = "eager"
    ) -> LearnedController:
        """From a checkpoint; ``mode`` (if given) must match the checkpoint's."""
        from clfnet.lit.checkpoints import load_module, training_run_id

        checkpoint = Path(checkpoint)
        module = load_module(checkpoint, mode)
        dataset = module.hparams["dataset"]  # upgraded by load_module (clfnet.migrations)
        self = cls(module, DatasetConfig.from_dict(dataset) if dataset else None, device, checkpoint, runtime)
        self.training_run_id = training_run_id(checkpoint)
        return self

    @classmethod
    def from_spec(
        cls,
        spec: str,
        tracking_uri: str | None = None,
        device: str = "cpu",
        mode: str | None = None,
        runtime: str = "eager",
    ) -> LearnedController:
        """From a checkpoint path, ``latest``, a training config (its run's last checkpoint) or a
        registered model, ``models:/NAME/VERSION`` or ``models:/NAME@ALIAS``, in the registry of
        ``tracking_uri`` (as :func:`clfnet.tracking.resolve_tracking_uri` chooses it)."""
        from clfnet.lit.checkpoints import resolve_checkpoint

        if not spec.startswith("models:/"):
            return cls.load(resolve_checkpoint(spec), device=device, mode=mode, runtime=runtime)
        from clfnet.lineage import resolve_model
        from clfnet.tracking import resolve_tracking_uri

        model = resolve_model(spec, resolve_tracking_uri(tracking_uri))
        self = cls.load(model.checkpoint, device=device, mode=mode, runtime=runtime)
        model.check(self.head, self.mode, self.weights_sha256)
        self.training_run_id = self.training_run_id or model.run_id
        self.model_version = model.uri
        return self

    def lanes(self, k: int) -> list[LearnedController]:
        lanes = [copy.copy(self) for _ in range(k)]
        for lane in lanes:
            lane.prediction = None
            if self.fusion is not None:
                lane.fusion = CubeFusion(self.fusion.config, tuple(self.fusion.scale.tolist()))
            if self.yaw_hold is not None:
                lane.yaw_hold = YawHold(self.yaw_hold.far_m)
            if self.presence_hold is not None:
                lane.presence_hold = PresenceHold()
            if self.recalibration is not None:
                lane.recalibration = self.recalibration.fresh()
            if self.table is not None:
                lane.table = TableFit(self.table.tolerance, self.table.bias)
        return lanes

    def __call__(self, obs: Observation) -> tuple[float, np.ndarray]:
        return self.answer([self], [obs])[0]

    @staticmethod
    @torch.inference_mode()
    def answer(
        lanes: list[LearnedController], observations: list[Observation]
    ) -> list[tuple[float, np.ndarray]]:
        """Each lane's V and dV, from one call of the network they share on the stacked
        observations; each lane's ``prediction`` (and fusion) is set from its row."""
        first = lanes[0]
        x, cubes, present = None, None, None
        if first.views:
            images = np.stack([np.stack([obs.images[v] for v in first.views]) for obs in observations])
            x = prepare_images(torch.from_numpy(images).to(first.device), first.augment, train=False)
        else:  # true-state perception: the ablation reads the simulator's cube poses
            cubes = np.stack([np.asarray(obs.cubes, dtype=np.float64) for obs in observations])
            present = np.stack([np.asarray(obs.present, dtype=bool) for obs in observations])
            cubes, present = (
                torch.from_numpy(cubes).to(first.device),
                torch.from_numpy(present).to(first.device),
            )
        joints = torch.from_numpy(np.stack([np.asarray(obs.theta, dtype=np.float64) for obs in observations]))
        if first.head == "thesis":  # V and dV from the network (its row 0: theta itself)
            out = first.module(x, joints.to(first.device), cubes, present)[0][:, 0].double().cpu()
            for i, lane in enumerate(lanes):
                lane.prediction = Prediction(float(out[i, 0]), out[i, 1:].numpy())
            return [(lane.prediction.V, lane.prediction.dV) for lane in lanes]
        from clfnet.models.grasp import GraspPrediction, predicted_present

        # The grasp head's network, then the exact cLf of its cubes at theta alone (the module's
        # forward computes it at the 6 Siamese neighbours too, for the training loss).
        model = first.module.model
        descriptor = joint_descriptor(joints).float().to(first.device)
        pred = model(x, descriptor, cubes, present)
        if first.recalibration is not None:  # each lane's cameras as its episode has corrected them
            tcp = tcp_pose(joints)[:, :3, 3]
            corrections = _corrections(lanes, observations, model, pred.tool.cpu(), tcp)
            pred = model.recast(pred, corrections.to(pred.xy.device))
        if first.fusion is not None:  # each lane's fused cubes instead of this step's
            fused = [
                lane.fusion(pred.xy[i].cpu(), pred.yaw_code[i].cpu(), pred.logit[i].cpu())
                for i, lane in enumerate(lanes)
            ]
            xy, code, logit = (torch.stack(parts) for parts in zip(*fused, strict=True))
            pred = GraspPrediction(logit, xy, code)
        if first.yaw_hold is not None:
            pred = hold_yaws([lane.yaw_hold for lane in lanes], pred, model, joints)
        if first.presence_hold is not None:
            pred = hold_presences([lane.presence_hold for lane in lanes], pred)
        mask = predicted_present(pred.logit).cpu()
        heights = None
        if first.table is not None:  # each lane's table as its episode has measured it
            placed = pred.refined if pred.refined is not None else pred.keypoints
            above = model.triangulate(placed.cpu())[..., 2] - model.geometry.cube_z
            heights = torch.tensor([lane.table(above[i], mask[i]) for i, lane in enumerate(lanes)])
            if first.geometry == "per-cube":
                heights = torch.stack([lane.table.cube_offsets(above.shape[1]) for lane in lanes])
            pred = model.recast(pred, heights=heights.to(pred.xy.device))
        poses = model.cube_poses(pred, positions=first.geometry, heights=heights).cpu()
        r = cube_clf(joints, poses, mask, **first.module.clf_scales)
        poses, mask = poses.cpu().numpy(), mask.cpu().numpy()
        for i, lane in enumerate(lanes):
            lane.prediction = Prediction(float(r.V[i]), r.dV[i].numpy(), poses[i], mask[i])
        return [(lane.prediction.V, lane.prediction.dV) for lane in lanes]


def _corrections(lanes: list[LearnedController], observations, model, tool, tcp) -> torch.Tensor:
    """Each lane's camera corrections ``(B, V, 3, 3)`` this step from the refined tool keypoints
    ``tool`` and the true tool points ``tcp``: over the episode's steps so far, or (hand-eye) from
    its calibration poses, which add to it when they are observed."""
    if lanes[0].calibration_poses is None:
        omega, inside = model.tool_rotations(tool, tcp)
        for i, lane in enumerate(lanes):
            lane.recalibration(omega[i], inside[i])
    else:
        seen, true, inside = model.tool_rays(tool, tcp)
        for i, (lane, obs) in enumerate(zip(lanes, observations, strict=True)):
            if obs.calibrating:
                lane.recalibration.add(seen[i], true[i], inside[i])
    # The answer to a calibration look moves nothing, so a hand-eye calibration is solved once, at
    # the reach's first step, not after every pose (hand-eye-focal's search takes about 70 ms).
    identity = torch.eye(3, dtype=torch.float64).expand(len(lanes[0].views), 3, 3)
    return torch.stack(
        [
            identity if obs.calibrating else lane.recalibration.corrections
            for lane, obs in zip(lanes, observations, strict=True)
        ]
    )


class LearnedWrapper:
    """A controller built on a learned one (``self.learned``), which reads its cameras'
    corrections, its table and its calibration poses through from it, and answers one
    observation as its batched ``answer`` does."""

    learned: LearnedController

    @property
    def calibration_deg(self) -> list[float]:
        return self.learned.calibration_deg

    @property
    def calibration_focal(self) -> list[float]:
        return self.learned.calibration_focal

    @property
    def calibration_poses(self) -> np.ndarray | None:
        return self.learned.calibration_poses

    @property
    def table_offset_m(self) -> float | None:
        return self.learned.table_offset_m

    def __call__(self, obs: Observation) -> tuple[float, np.ndarray]:
        return self.answer([self], [obs])[0]


class TeacherForced(LearnedWrapper):
    """The oracle drives; ``learned`` predicts at every step (``prediction``) and is not followed."""

    def __init__(self, learned: LearnedController, oracle: OracleController):
        self.learned, self.oracle = learned, oracle
        self.name = f"teacher-{learned.name}"
        self.views = learned.views
        self.checkpoint = learned.checkpoint
        self.training_run_id = learned.training_run_id
        self.weights_sha256 = learned.weights_sha256
        self.model_version = learned.model_version
        self.runtime = learned.runtime

    def reset(self) -> None:
        self.learned.reset()

    @property
    def prediction(self) -> Prediction | None:
        return self.learned.prediction

    def lanes(self, k: int) -> list[TeacherForced]:
        return [TeacherForced(learned, self.oracle) for learned in self.learned.lanes(k)]

    @staticmethod
    def answer(lanes: list[TeacherForced], observations) -> list[tuple[float, np.ndarray]]:
        LearnedController.answer([lane.learned for lane in lanes], observations)
        return OracleController.answer([lane.oracle for lane in lanes], observations)
