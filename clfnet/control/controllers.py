"""Controllers for closed-loop episodes: each returns V and dV/dtheta for an observation.

``OracleController`` differentiates the true cLf of the true state (``clfnet.lyapunov``): the
upper bound. ``LearnedController`` runs a trained checkpoint (either head, either pooling, images
or the true state) on the rendered images and the joint angles, exactly as in validation
(deterministic pad-and-resize, then the network); the grasp head's min runs over the cubes it
predicts present. ``TeacherForced`` lets the oracle drive while the learned model only predicts:
its shadow diagnostics are the model's accuracy on the oracle's own trajectories, which tells
on-distribution error apart from the drift that compounds when the model drives.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from clfnet.control.episode import Observation, Prediction
from clfnet.data.augment import AugmentConfig, prepare_images
from clfnet.data.config import DatasetConfig
from clfnet.lit.checkpoints import weights_sha256
from clfnet.lyapunov import DEFAULT_APPROACH_SCALE, DEFAULT_POSITION_SCALE, cube_clf


class OracleController:
    name = "oracle"
    views: tuple[str, ...] = ()
    prediction = None

    def __init__(
        self, position_scale: float = DEFAULT_POSITION_SCALE, approach_scale: float = DEFAULT_APPROACH_SCALE
    ):
        self.clf_scales = {"position_scale": position_scale, "approach_scale": approach_scale}

    def __call__(self, obs: Observation) -> tuple[float, np.ndarray]:
        r = cube_clf(obs.theta, obs.cubes, obs.present, **self.clf_scales)
        return float(r.V), r.dV.numpy()


class LearnedController:
    """A trained ``ClfLitModule`` in the loop; ``dataset`` is the config it was trained on."""

    def __init__(self, module, dataset: DatasetConfig | None = None, device: str = "cpu", checkpoint=None):
        self.device = torch.device(device)
        self.module = module.eval().to(self.device)
        hp = module.hparams
        self.mode = hp["mode"]
        self.head, self.pool = hp.get("head", "thesis"), hp.get("pool", "avg")
        self.perception = hp.get("perception", "images")
        self.name = f"learned-{self.head}-{self.mode}" + (
            "-true_state" if self.perception == "true_state" else ""
        )
        self.views = ("left", "right") if self.mode == "stereo" else ("left",)
        if self.perception == "true_state":
            self.views = ()
        self.augment = AugmentConfig(size=int(hp.get("image_size", 224)))
        self.dataset = dataset
        self.checkpoint = checkpoint
        self.training_run_id = None
        self.weights_sha256 = weights_sha256(module.state_dict())  # what it is, wherever it was saved
        self.prediction: Prediction | None = None

    @classmethod
    def load(cls, checkpoint: str | Path, device: str = "cpu", mode: str | None = None) -> LearnedController:
        """From a checkpoint; ``mode`` (if given) must match the checkpoint's."""
        from clfnet.lit.checkpoints import load_module, training_run_id

        checkpoint = Path(checkpoint)
        module = load_module(checkpoint, mode)
        dataset = module.hparams.get("dataset")
        if dataset and "approach_scale" not in dataset:  # trained before it existed: isotropic labels
            dataset = {**dataset, "approach_scale": dataset["position_scale"]}
        self = cls(module, DatasetConfig.from_dict(dataset) if dataset else None, device, checkpoint)
        self.training_run_id = training_run_id(checkpoint)
        return self

    @torch.inference_mode()
    def __call__(self, obs: Observation) -> tuple[float, np.ndarray]:
        x, cubes, present = None, None, None
        if self.views:
            images = np.stack([obs.images[v] for v in self.views])[None]  # (1, views, H, W, 3)
            x = prepare_images(torch.from_numpy(images).to(self.device), self.augment, train=False)
        else:  # true-state perception: the ablation reads the simulator's cube poses
            cubes = torch.from_numpy(np.asarray(obs.cubes, dtype=np.float64))[None].to(self.device)
            present = torch.from_numpy(np.asarray(obs.present, dtype=bool))[None].to(self.device)
        joints = torch.from_numpy(np.asarray(obs.theta, dtype=np.float64))[None].to(self.device)
        out, pred = self.module(x, joints, cubes, present)
        out = out[0, 0].double().cpu()
        V, dV = float(out[0]), out[1:].numpy()
        self.prediction = Prediction(V, dV)
        if pred is not None:
            from clfnet.models.grasp import predicted_present

            self.prediction.cubes = self.module.model.cube_poses(pred)[0].cpu().numpy()
            self.prediction.present = predicted_present(pred.logit)[0].cpu().numpy()
        return V, dV


class TeacherForced:
    """The oracle drives; ``learned`` predicts at every step (``prediction``) and is not followed."""

    def __init__(self, learned: LearnedController, oracle: OracleController):
        self.learned, self.oracle = learned, oracle
        self.name = f"teacher-{learned.name}"
        self.views = learned.views
        self.checkpoint = learned.checkpoint
        self.training_run_id = learned.training_run_id
        self.weights_sha256 = learned.weights_sha256

    @property
    def prediction(self) -> Prediction | None:
        return self.learned.prediction

    def __call__(self, obs: Observation) -> tuple[float, np.ndarray]:
        self.learned(obs)
        return self.oracle(obs)
