"""The MLflow pyfunc model of a clfnet controller, as MLflow loads it: this file is copied into the
model (MLflow's "models from code") and imports nothing of clfnet. Its network is the exported
program of :mod:`clfnet.export` (``torch.export``): the image preparation, the network, the
exact cLf of the predicted cubes (grasp head) and the velocity command, in one graph. The command
is the closed loop's: through the table's control barrier at the trained scene's table
(``spec.json``'s ``table_barrier``: its rate, margin and table height).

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
        """The images ``(N, V, H, W, 3)`` and joints ``(N, 6)`` of an input. MLflow's schema
        enforcement (the signature) has refused a missing view, a wrong dtype and a wrong image
        or joint shape before ``predict``; what it cannot see is a batch size that differs between
        the views and the joints, refused here (InputError)."""
        views, (height, width) = self.spec["views"], self.spec["image_hw"]
        joints = np.asarray(model_input["joints"], dtype=np.float64)
        images = [np.asarray(model_input[view]) for view in views]
        for view, image in zip(views, images, strict=True):
            if len(image) != len(joints):
                raise InputError(
                    f"{view} must be uint8 ({len(joints)}, {height}, {width}, 3), one RGB image per row of "
                    f"joints at the trained resolution, got {image.dtype} {image.shape}"
                )
        return np.stack(images, 1), joints

    def predict(self, context, model_input, params=None):
        import torch

        images, joints = self.check(model_input)
        with torch.no_grad():
            outputs = self.network(torch.from_numpy(images), torch.from_numpy(joints))
        return {name: value.numpy() for name, value in zip(self.spec["outputs"], outputs, strict=True)}


mlflow.models.set_model(ClfController())
