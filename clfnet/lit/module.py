"""The Lightning module: the compound loss around a network, and per-sample validation.

``head="thesis"`` trains the thesis's ``ClfRegressor`` (SPEC §6-§7); ``head="grasp"`` trains
``GraspRegressor``, whose V and dV are the exact cLf of its predicted cube poses, with the same
loss on V and dV plus ``pose_weight`` times the direct pose term (``clfnet.models.grasp``).
The V and dV loss reaches the predicted positions but, unless ``yaw_clf_gradient``, not the yaw:
through a min over four grasp frames and the angle of an unnormalised code its gradient there
was 30-50x the pose term's and left the yaw at chance (issue 11); the pose term trains the yaw.

Every epoch logs, for train and val: ``loss`` (L), ``l_d``, ``l_d_V``, ``l_d_grad``, ``l_c`` and
the unweighted ``mse_V``, ``mse_dV``, ``cosine`` and ``descent_fraction``. Every validation
epoch also writes one table of every validation sample (``per_sample/epoch_NNN.parquet``), its
loss percentiles, and the indices of its worst samples (``per_sample/worst_epoch_NNN.json``).
Under DDP the rows of all ranks are gathered and de-duplicated by sample index.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import torch

from clfnet.kinematics import joint_descriptor, siamese_descriptors, tcp_pose
from clfnet.lit.loss import clf_loss
from clfnet.models.grasp import GraspGeometry, GraspRegressor, pose_loss, siamese_clf
from clfnet.models.regressor import ClfRegressor
from clfnet.tracking import log_table

HEADS = ("thesis", "grasp")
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


class ClfLitModule(pl.LightningModule):
    def __init__(
        self,
        *,
        mode: str = "stereo",
        init: str = "auto",
        weights_path: str | None = None,
        alpha: float = 1.0,
        beta: float = 6.0,
        gamma: float = 0.5,
        dtheta: float = 0.05,
        lr: float = 5e-4,
        plateau_factor: float = 0.5,
        plateau_patience: int = 5,
        plateau_monitor: str = "val/loss",
        top_k: int = 20,
        channels_last: bool = True,
        image_size: int = 224,
        dataset: dict | None = None,
        head: str = "thesis",
        pool: str = "avg",
        perception: str = "images",
        pose_weight: float = 1.0,
        trunk_size: int | None = None,
        yaw_clf_gradient: bool = False,
        refine: bool = False,
    ):
        """``image_size`` (the network's input side) and ``dataset`` (the training dataset's config,
        cameras and position scale included) are stored so that a checkpoint can be deployed in
        the scene it was trained for (``clfnet.control``); so are ``head``, ``pool`` and
        ``perception``, so that it is rebuilt as it was trained."""
        super().__init__()
        if head not in HEADS:
            raise ValueError(f"model.head must be one of {', '.join(HEADS)}, got {head!r}")
        if not (isinstance(pose_weight, int | float) and pose_weight >= 0):
            raise ValueError(f"loss.pose_weight must be >= 0, got {pose_weight!r}")
        if head == "grasp" and perception == "images" and pose_weight == 0 and not yaw_clf_gradient:
            raise ValueError(
                "loss.pose_weight 0 leaves the grasp head's yaw untrained (loss.yaw_clf_gradient is off)"
            )
        self.save_hyperparameters()
        from clfnet.data.config import DatasetConfig

        scene = DatasetConfig.from_dict(dataset) if dataset else DatasetConfig(samples=1)
        self.clf_scales = scene.clf_scales
        if head == "thesis":
            if trunk_size is not None or refine:
                raise ValueError(
                    "model.trunk_size and model.refine are for the grasp head's glimpses; the thesis head has "
                    "none (set model.refine=false: the default is the grasp head's)"
                )
            self.model = ClfRegressor(mode, init, weights_path, channels_last, pool, perception)
        else:
            self.geometry = GraspGeometry.from_sim(scene.sim)
            self.model = GraspRegressor(
                mode, init, weights_path, channels_last, pool, perception, self.geometry, trunk_size, refine
            )
        self._val_rows: list[dict] = []
        self.pose_metrics = POSE_METRICS if head == "grasp" else ()
        if head == "grasp" and pool == "spatial_softmax" and perception == "images":
            self.pose_metrics += ("keypoint_error_px",) + (("refined_error_px",) if refine else ())
        self.metric_names = EPOCH_METRICS + self.pose_metrics

    # --- forward and loss -----------------------------------------------------------------
    def forward(self, images, joints: torch.Tensor, cubes=None, present=None, mask=None):
        """Outputs ``(B, 7, 7)`` (V-hat and dV-hat at the 7 Siamese rows) and, for the grasp head,
        its :class:`~clfnet.models.grasp.GraspPrediction` (else None).

        images ``(B, V, 3, H, W)`` (unused with true-state perception); joints ``(B, 6)`` rad;
        cubes ``(B, 3, 7)`` and present ``(B, 3)``: the true state, read only by true-state
        perception. mask ``(B, 3)``: the cubes the grasp head's min runs over (training: the
        true ones); None takes its predicted presence.
        """
        if self.hparams.head == "thesis":
            rows = siamese_descriptors(joints.double(), self.hparams.dtheta).float()
            return self.model(images, rows, cubes, present), None
        from clfnet.models.grasp import predicted_present

        pred = self.model(images, joint_descriptor(joints.double()).float(), cubes, present)
        if mask is None:
            mask = predicted_present(pred.logit)
        poses = self.model.cube_poses(pred, yaw_gradient=self.hparams.yaw_clf_gradient)
        out = siamese_clf(joints, poses, mask, self.hparams.dtheta, **self.clf_scales)
        return out, pred

    def _terms(self, batch) -> dict:
        grasp = self.hparams.head == "grasp"
        out, pred = self(
            batch["images"],
            batch["joints"],
            batch["cubes"],
            batch["present"],
            mask=batch["present"] if grasp else None,
        )
        h = self.hparams
        terms = clf_loss(
            out.float(), batch["V"], batch["dV"], alpha=h.alpha, beta=h.beta, gamma=h.gamma, dtheta=h.dtheta
        )
        if grasp:
            pose = pose_loss(pred, batch["cubes"], batch["present"], self.geometry)
            terms.update(pose)
            terms["loss"] = terms["loss"] + h.pose_weight * pose["pose"]
            if pred.keypoints is not None:
                terms.update(
                    self._keypoint_errors(pred, batch["cubes"], batch["present"], batch["images"].shape[-1])
                )
        if not torch.isfinite(terms["loss"]).all():
            bad = batch["index"][~torch.isfinite(terms["loss"])].tolist()
            raise NonFiniteLoss(
                f"non-finite loss for sample(s) {bad[:10]}: check the dataset and the learning rate"
            )
        return terms

    @torch.no_grad()
    def _keypoint_errors(self, pred, cubes, present, size: int) -> dict:
        """Per sample, the keypoints' (and the refined points') distance in input pixels to where
        the cameras see the present cubes' centroids, averaged over the views and those cubes."""
        true = self.model.image_points(cubes[..., :3])  # (B, V, 3, 2) in [-1, 1]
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
        terms = self._terms(batch)
        self._log_epoch("val", terms, len(batch["V"]))
        row = {k: terms[k].detach() for k in PER_SAMPLE + self.pose_metrics}
        row["index"] = batch["index"]
        row["V_true"], row["target"], row["margin"] = batch["V"], batch["target"].long(), batch["margin"]
        row["visibility"] = batch["visibility"].flatten(1)  # (B, 3 cubes x 2 cameras)
        target_xyz = batch["cubes"][torch.arange(len(batch["V"])), batch["target"].long(), :3]
        row["distance"] = (tcp_pose(batch["joints"].double())[:, :3, 3].float() - target_xyz).norm(dim=-1)
        self._val_rows.append(row)

    # --- per-sample tables ---------------------------------------------------------------
    def _gather_rows(self) -> dict[str, np.ndarray]:
        rows = {k: torch.cat([r[k] for r in self._val_rows]) for k in self._val_rows[0]}
        self._val_rows.clear()
        if self.trainer.world_size > 1:
            n = torch.tensor([len(rows["index"])], device=self.device)
            sizes = self.all_gather(n).flatten().tolist()
            top = max(sizes)
            gathered = {}
            for k, v in rows.items():
                pad = torch.zeros((top - len(v), *v.shape[1:]), dtype=v.dtype, device=v.device)
                full = self.all_gather(torch.cat([v, pad]))  # (world, top, ...)
                gathered[k] = torch.cat([full[r, : sizes[r]] for r in range(len(sizes))])
            rows = gathered
        rows = {
            k: v.float().cpu().numpy() if v.is_floating_point() else v.cpu().numpy() for k, v in rows.items()
        }
        # The distributed sampler repeats samples to even out ranks: keep each index once.
        _, first = np.unique(rows["index"], return_index=True)
        return {k: v[first] for k, v in rows.items()}

    def on_validation_epoch_end(self) -> None:
        if not self._val_rows:
            return
        rows = self._gather_rows()
        if self.trainer.sanity_checking:
            return
        loss = rows["loss"]
        self.log_dict(
            {
                "val/loss_p50": float(np.percentile(loss, 50)),
                "val/loss_p95": float(np.percentile(loss, 95)),
                "val/loss_max": float(loss.max()),
            },
            rank_zero_only=True,
        )
        if self.trainer.is_global_zero:
            self._write_table(rows)

    def _write_table(self, rows: dict[str, np.ndarray]) -> None:
        import pandas as pd

        epoch = self.current_epoch
        vis = rows.pop("visibility")
        table = pd.DataFrame({k: v for k, v in rows.items()})
        cameras = ("left", "right")
        for j, cube in enumerate(("red", "green", "blue")):
            for m, cam in enumerate(cameras):
                table[f"vis_{cube}_{cam}"] = vis[:, 2 * j + m]
        table["target_visibility"] = vis.reshape(-1, 3, 2)[np.arange(len(table)), table["target"]].min(1)
        table.insert(0, "epoch", epoch)
        worst = table.nlargest(self.hparams.top_k, "loss")[["index", "loss", "margin", "target_visibility"]]
        worst_json = {"epoch": epoch, "worst": worst.to_dict(orient="records")}
        logger = self.logger
        with tempfile.TemporaryDirectory() as tmp:
            table_path = Path(tmp) / f"epoch_{epoch:03d}.parquet"
            worst_path = Path(tmp) / f"worst_epoch_{epoch:03d}.json"
            table.to_parquet(table_path, index=False)
            worst_path.write_text(json.dumps(worst_json, indent=1))
            if (
                logger is not None
                and hasattr(logger, "run_id")
                and hasattr(logger.experiment, "log_artifact")
            ):
                for path in (table_path, worst_path):
                    logger.experiment.log_artifact(logger.run_id, str(path), artifact_path="per_sample")
                # MLflow's own table format too: the UI sorts, filters and compares it across runs.
                log_table(logger.experiment, logger.run_id, table, f"per_sample/epoch_{epoch:03d}.json")
                worst_ids = ",".join(str(int(i)) for i in worst["index"])
                logger.experiment.set_tag(logger.run_id, "worst_val_samples", worst_ids)
            else:
                out = Path(self.trainer.default_root_dir) / "per_sample"  # no MLflow logger
                out.mkdir(parents=True, exist_ok=True)
                for path in (table_path, worst_path):
                    (out / path.name).write_bytes(path.read_bytes())

    # --- optimisation ----------------------------------------------------------------------
    def configure_optimizers(self):
        h = self.hparams
        optimizer = torch.optim.Adam(self.parameters(), lr=h.lr)
        scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            optimizer, mode="min", factor=h.plateau_factor, patience=h.plateau_patience
        )
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "monitor": h.plateau_monitor},
        }
