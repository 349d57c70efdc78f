"""The Lightning module: the compound loss around a network, and per-sample validation.

``head="thesis"`` trains the thesis's ``ClfRegressor`` (SPEC §6-§7); ``head="grasp"`` trains
``GraspRegressor``, whose V and dV are the exact cLf of its predicted cube poses, with the same
loss on V and dV plus ``pose_weight`` times the direct pose term (``clfnet.models.grasp``).
The V and dV loss reaches the predicted positions but, unless ``yaw_clf_gradient``, not the yaw:
through a min over four grasp frames and the angle of an unnormalised code its gradient there
was 30-50x the pose term's and left the yaw at chance (issue 11); the pose term trains the yaw.

Every epoch logs, for train and val: ``loss`` (L), ``l_d``, ``l_d_V``, ``l_d_grad``, ``l_c`` and
the unweighted ``mse_V``, ``mse_dV``, ``cosine`` and ``descent_fraction``. ``validation_step``
returns every validation sample's row; :class:`clfnet.lit.per_sample.PerSampleTables`, a
callback, gathers and writes them (the module itself writes no file and knows no tracker).
"""

from __future__ import annotations

import dataclasses

import lightning.pytorch as pl
import torch

from clfnet.kinematics import joint_descriptor, siamese_descriptors, tcp_pose
from clfnet.lit.loss import clf_loss
from clfnet.models.config import ModelConfig
from clfnet.models.geometry import GraspGeometry
from clfnet.models.grasp import GraspRegressor
from clfnet.models.grasp_loss import pose_loss, seen_targets, siamese_clf, tool_loss
from clfnet.models.regressor import ClfRegressor

#: The grasp head's extra metrics, per epoch and per validation sample.
POSE_METRICS = ("pose", "position_error_m", "yaw_error_deg", "presence_accuracy")

EPOCH_METRICS = ("loss", "l_d", "l_d_V", "l_d_grad", "l_c", "mse_V", "mse_dV", "cosine", "descent")
PER_SAMPLE = (
    "loss",
    "l_d",
    "l_d_V",
    "l_d_grad",
    "l_c",
    "mse_V",
    "mse_dV",
    "cosine",
    "descent",
    "V_pred",
    "grad_error",
)


class NonFiniteLoss(RuntimeError):
    pass


#: The learning-rate schedules (``optim.schedule``).
SCHEDULES = ("plateau", "cosine")


def _check_training(pose_weight, trains_a_yaw: bool, yaw_clf_gradient: bool, schedule: str) -> None:
    if schedule not in SCHEDULES:
        raise ValueError(f"optim.schedule must be one of {', '.join(SCHEDULES)}, got {schedule!r}")
    if not (isinstance(pose_weight, int | float) and pose_weight >= 0):
        raise ValueError(f"loss.pose_weight must be >= 0, got {pose_weight!r}")
    if trains_a_yaw and pose_weight == 0 and not yaw_clf_gradient:
        raise ValueError(
            "loss.pose_weight 0 leaves the grasp head's yaw untrained (loss.yaw_clf_gradient is off)"
        )


def _pose_metrics(config: ModelConfig, perception: str) -> tuple[str, ...]:
    """The grasp head's per-sample pose metrics (none for the thesis head): with keypoints, their
    errors, and those of the refined points and the tool's where the head has them."""
    if config.head != "grasp":
        return ()
    if config.pool != "spatial_softmax" or perception != "images":
        return POSE_METRICS
    refined = ("refined_error_px",) if config.refine else ()
    return (
        *POSE_METRICS,
        "keypoint_error_px",
        *refined,
        *(("tool_error_px",) if config.tool_keypoint else ()),
    )


class ClfLitModule(pl.LightningModule):
    """Every argument is required: the defaults live in the config dataclasses, and a module is
    built from a config by :meth:`from_config` or from a checkpoint's stored hyperparameters by
    :func:`clfnet.lit.checkpoints.load_module` (through :mod:`clfnet.migrations`). The arguments
    are the flat hyperparameters a checkpoint stores (plain values: it stays loadable with
    ``weights_only=True``)."""

    def __init__(
        self,
        *,
        mode: str,
        perception: str,
        head: str,
        pool: str,
        trunk_size: int | None,
        refine: bool,
        tool_keypoint: bool,
        seen_cameras: bool,
        tool_jitter: float,
        glimpse_grid: int,
        glimpse_pixels: int,
        init: str,
        weights_path: str | None,
        alpha: float,
        beta: float,
        gamma: float,
        dtheta: float,
        pose_weight: float,
        yaw_clf_gradient: bool,
        lr: float,
        schedule: str,
        plateau_factor: float,
        plateau_patience: int,
        plateau_monitor: str,
        channels_last: bool,
        image_size: int,
        dataset: dict | None,
    ):
        """``image_size`` (the network's input side) and ``dataset`` (the training dataset's config,
        cameras and position scale included) are stored so that a checkpoint can be deployed in
        the scene it was trained for (``clfnet.control``); so are the model's keys, so that it is
        rebuilt as it was trained. ``dataset`` None: a checkpoint older than the key, whose scene
        is the default one."""
        super().__init__()
        _check_training(pose_weight, head == "grasp" and perception == "images", yaw_clf_gradient, schedule)
        self.save_hyperparameters()
        from clfnet.data.config import DatasetConfig

        scene = DatasetConfig.from_dict(dataset) if dataset else DatasetConfig(samples=1)
        self.clf_scales = scene.clf_scales
        # the model's keys, as stored; checked by the network it builds (Perceiving._perceive)
        config = ModelConfig(**{f.name: self.hparams[f.name] for f in dataclasses.fields(ModelConfig)})
        if head == "thesis":
            self.model = ClfRegressor(config, mode, perception, channels_last)
        else:
            self.geometry = GraspGeometry.from_sim(scene.sim)
            self.model = GraspRegressor(config, mode, perception, channels_last, self.geometry)
        self.pose_metrics = _pose_metrics(config, perception)
        self.metric_names = EPOCH_METRICS + self.pose_metrics

    @classmethod
    def from_config(cls, config, dataset) -> ClfLitModule:
        """The module of a training config (``clfnet.lit.config.TrainConfig``) trained on the store
        whose ``DatasetConfig`` is ``dataset``: the one place that turns a config into a module."""
        return cls(
            mode=config.data.mode,
            perception=config.data.perception,
            **dataclasses.asdict(config.model),
            **dataclasses.asdict(config.loss),
            **dataclasses.asdict(config.optim),
            plateau_monitor="train/loss" if config.overfit else "val/loss",
            channels_last=config.trainer.channels_last,
            image_size=config.data.augment_config.size,
            dataset=dataset.to_dict(),
        )

    # --- forward and loss -----------------------------------------------------------------
    def forward(
        self, images, joints: torch.Tensor, cubes=None, present=None, mask=None, heights=None, seen=None
    ):
        """Outputs ``(B, 7, 7)`` (V-hat and dV-hat at the 7 Siamese rows) and, for the grasp head,
        its :class:`~clfnet.models.grasp.GraspPrediction` (else None).

        images ``(B, V, 3, H, W)`` (unused with true-state perception); joints ``(B, 6)`` rad;
        cubes ``(B, 3, 7)`` and present ``(B, 3)``: the true state, read only by true-state
        perception. mask ``(B, 3)``: the cubes the grasp head's min runs over (training: the
        true ones); None takes its predicted presence. heights ``(B, 3)``: the z (m) the grasp head's
        cLf gives its cubes in place of the resting plane's (training: the true ones; the head
        places x, y and yaw, and in the loop its geometry gives the height, issue 36). seen: in
        training with ``model.seen_cameras``, the cameras the images were rendered with and the
        rig's shift of each cube's position (:func:`~clfnet.models.grasp_loss.seen_targets`),
        added to the head's before its cLf.
        """
        if self.hparams.head == "thesis":
            rows = siamese_descriptors(joints.double(), self.hparams.dtheta).float()
            return self.model(images, rows, cubes, present), None
        from clfnet.models.grasp import predicted_present

        tool = tcp_pose(joints.double())[:, :3, 3] if self.hparams.tool_keypoint and self.training else None
        cameras, shift = seen if seen is not None else (None, None)
        pred = self.model(
            images, joint_descriptor(joints.double()).float(), cubes, present, tool=tool, cameras=cameras
        )
        if shift is not None:
            pred = pred._replace(xy=pred.xy + shift.to(pred.xy))
        if mask is None:
            mask = predicted_present(pred.logit)
        poses = self.model.cube_poses(pred, yaw_gradient=self.hparams.yaw_clf_gradient)
        if heights is not None:
            poses = torch.cat([poses[..., :2], heights.to(poses)[..., None], poses[..., 3:]], -1)
        out = siamese_clf(joints, poses, mask, self.hparams.dtheta, **self.clf_scales)
        return out, pred

    def _terms(self, batch) -> dict:
        h = self.hparams
        grasp = h.head == "grasp"
        # With model.seen_cameras, a randomised sample's targets are where its rendered cameras see
        # the cubes and the tool; a plain sample (no rig draws) keeps the calibrated ones.
        cameras = ray_true = seen = None
        if grasp and h.seen_cameras and "rig" in batch:
            cameras = self.model.seen_cameras(batch["rig"])
            ray_true, shift = seen_targets(self.model, batch["cubes"], cameras)
            seen = (cameras, shift)
        out, pred = self(
            batch["images"],
            batch["joints"],
            batch["cubes"],
            batch["present"],
            mask=batch["present"] if grasp else None,
            heights=batch["cubes"][..., 2] if grasp else None,
            seen=seen,
        )
        terms = clf_loss(
            out.float(), batch["V"], batch["dV"], alpha=h.alpha, beta=h.beta, gamma=h.gamma, dtheta=h.dtheta
        )
        if grasp:
            pose = pose_loss(pred, batch["cubes"], batch["present"], self.geometry, ray_true)
            terms.update(pose)
            if pred.tool is not None:  # where the cameras see the tool (forward kinematics)
                tcp = tcp_pose(batch["joints"].double())[:, :3, 3]
                true = self.model.image_points(tcp[:, None], cameras)[:, :, 0]
                terms.update(tool_loss(pred, true, batch["images"].shape[-1]))
                terms["pose"] = terms["pose"] + terms["pose_tool"]
            terms["loss"] = terms["loss"] + h.pose_weight * terms["pose"]
            if pred.keypoints is not None:
                size = batch["images"].shape[-1]
                terms.update(self._keypoint_errors(pred, batch["cubes"], batch["present"], size, cameras))
        if not torch.isfinite(terms["loss"]).all():
            bad = batch["index"][~torch.isfinite(terms["loss"])].tolist()
            raise NonFiniteLoss(
                f"non-finite loss for sample(s) {bad[:10]}: check the dataset and the learning rate"
            )
        return terms

    @torch.no_grad()
    def _keypoint_errors(self, pred, cubes, present, size: int, cameras=None) -> dict:
        """Per sample, the keypoints' (and the refined points') distance in input pixels to where
        the cameras (the calibrated ones, or ``cameras``) see the present cubes' centroids,
        averaged over the views and those cubes."""
        true = self.model.image_points(cubes[..., :3], cameras)  # (B, V, 3, 2) in [-1, 1]
        weight = present.double()
        count = weight.sum(-1).clamp(min=1)
        out = {}
        for name, points in (("keypoint_error_px", pred.keypoints), ("refined_error_px", pred.refined)):
            if points is not None:
                px = ((points.double() - true) * (size / 2)).norm(dim=-1).mean(1)  # (B, 3)
                out[name] = ((px * weight).sum(-1) / count).float()
        return out

    def _log_epoch(self, stage: str, terms: dict, batch_size: int) -> None:
        metrics = {
            f"{stage}/{'descent_fraction' if k == 'descent' else k}": terms[k].mean()
            for k in self.metric_names
        }
        self.log_dict(metrics, on_step=False, on_epoch=True, batch_size=batch_size, sync_dist=True)

    def training_step(self, batch, batch_idx):
        terms = self._terms(batch)
        self._log_epoch("train", terms, len(batch["V"]))
        return terms["loss"].mean()

    def validation_step(self, batch, batch_idx):
        """The batch's per-sample rows (what :class:`clfnet.lit.per_sample.PerSampleTables` tables)."""
        terms = self._terms(batch)
        self._log_epoch("val", terms, len(batch["V"]))
        row = {k: terms[k].detach() for k in PER_SAMPLE + self.pose_metrics}
        row["index"] = batch["index"]
        row["V_true"], row["target"], row["margin"] = batch["V"], batch["target"].long(), batch["margin"]
        row["visibility"] = batch["visibility"].flatten(1)  # (B, 3 cubes x 2 cameras)
        target_xyz = batch["cubes"][torch.arange(len(batch["V"])), batch["target"].long(), :3]
        row["distance"] = (tcp_pose(batch["joints"].double())[:, :3, 3].float() - target_xyz).norm(dim=-1)
        return row

    # --- optimisation ----------------------------------------------------------------------
    def configure_optimizers(self):
        h = self.hparams
        optimizer = torch.optim.Adam(self.parameters(), lr=h.lr)
        if h.schedule == "cosine":  # to 0 at the fit's last step (max_epochs x batches per epoch)
            steps = max(int(self.trainer.estimated_stepping_batches), 1)
            cosine = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=steps)
            return {"optimizer": optimizer, "lr_scheduler": {"scheduler": cosine, "interval": "step"}}
        scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            optimizer, mode="min", factor=h.plateau_factor, patience=h.plateau_patience
        )
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "monitor": h.plateau_monitor},
        }
