"""The MLflow pyfunc model of a clfnet controller, as MLflow loads it: this file is copied into the
model (MLflow's "models from code") and imports nothing of clfnet. Its network is the exported
program of :mod:`clfnet.export` (``torch.export``): the image preparation, the network, the
exact cLf of the predicted cubes (grasp head) and the velocity command, in one graph.

``predict({"left": uint8 (N, H, W, 3), "right": ... (stereo only), "joints": float (N, 6)})``
returns ``{"V": (N,), "dV": (N, 6), "velocity": (N, 6)}`` and, for the grasp head,
``"cubes": (N, 3, 7)`` (x, y, z, qx, qy, qz, qw in the world frame, m) and ``"present": (N, 3)``.
The images are the cameras' at the resolution the model was trained on (``spec.json``).
"""

from __future__ import annotations

import json

import mlflow
import numpy as np
from mlflow.pyfunc import PythonModel


class InputError(ValueError):
    """An input of the wrong keys, shape or dtype: what was expected, in one line."""


class ClfController(PythonModel):
    def load_context(self, context):
        import torch

        with open(context.artifacts["spec"]) as f:
            self.spec = json.load(f)
        self.network = torch.export.load(context.artifacts["network"]).module()

    def check(self, model_input) -> tuple[np.ndarray, np.ndarray]:
        """The images ``(N, V, H, W, 3)`` and joints ``(N, 6)`` of a valid input, else InputError."""
        views, (height, width) = self.spec["views"], self.spec["image_hw"]
        if not isinstance(model_input, dict):
            raise InputError(
                f"the input must be a dict of arrays {views + ['joints']}, got {type(model_input).__name__}"
            )
        expected = {*views, "joints"}
        if set(model_input) != expected:
            raise InputError(
                f"the input must have exactly the keys {sorted(expected)}, got {sorted(model_input)}"
            )
        joints = np.asarray(model_input["joints"])
        if joints.ndim != 2 or joints.shape[1] != 6 or not np.issubdtype(joints.dtype, np.floating):
            raise InputError(
                f"joints must be float (N, 6) joint angles in rad, got {joints.dtype} {joints.shape}"
            )
        images = []
        for view in views:
            image = np.asarray(model_input[view])
            if image.dtype != np.uint8 or image.shape != (len(joints), height, width, 3):
                raise InputError(
                    f"{view} must be uint8 ({len(joints)}, {height}, {width}, 3), one RGB image per row of "
                    f"joints at the trained resolution, got {image.dtype} {image.shape}"
                )
            images.append(image)
        return np.stack(images, 1), joints.astype(np.float64)

    def predict(self, context, model_input, params=None):
        import torch

        images, joints = self.check(model_input)
        with torch.no_grad():
            outputs = self.network(torch.from_numpy(images), torch.from_numpy(joints))
        return {name: value.numpy() for name, value in zip(self.spec["outputs"], outputs, strict=True)}


mlflow.models.set_model(ClfController())
