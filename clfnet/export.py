"""A trained controller as something anyone can load and call: its network exported with
``torch.export`` (the image preparation, the network, the exact cLf and the velocity command in
one graph, batch size free) and wrapped as an MLflow pyfunc model (:mod:`clfnet.pyfunc_model`),
which ``mlflow.pyfunc.load_model`` loads and ``mlflow models serve`` serves without clfnet.

A head that sees the true state (``perception: true_state``) reads the simulator's cube poses,
which no camera gives: it is not exported (:class:`NotExportable`).
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import torch

from clfnet.control.episode import EpisodeConfig
from clfnet.data.augment import AugmentConfig, prepare_images
from clfnet.kinematics import joint_descriptor, siamese_descriptors
from clfnet.lyapunov import cube_clf, velocity_command
from clfnet.sim.scene import views_of

CODE = Path(__file__).with_name("pyfunc_model.py")
GRASP_OUTPUTS = ("V", "dV", "velocity", "cubes", "present")
THESIS_OUTPUTS = ("V", "dV", "velocity")
#: The velocity command's joint-speed limit (rad/s): the closed loop's.
MAX_SPEED = EpisodeConfig.max_speed


class NotExportable(ValueError):
    """A checkpoint whose head needs what no exported network is given (the true cube poses)."""


class ControllerNetwork(torch.nn.Module):
    """uint8 images ``(N, V, H, W, 3)`` as the cameras give them and joints ``(N, 6)`` (rad) ->
    V ``(N,)``, dV ``(N, 6)``, the velocity command ``(N, 6)`` and, for the grasp head, the
    predicted cube poses ``(N, 3, 7)`` and presence ``(N, 3)``: what ``LearnedController`` computes
    at a step, for a batch."""

    def __init__(self, module):
        super().__init__()
        hp = module.hparams
        if hp["perception"] != "images":
            raise NotExportable(
                f"a {hp['head']} head with perception {hp['perception']} reads the simulator's cube poses: "
                "there is no camera input to export it for"
            )
        self.net, self.head, self.dtheta = module.model, hp["head"], hp["dtheta"]
        self.augment = AugmentConfig(size=int(hp["image_size"]))
        self.clf_scales = module.clf_scales

    def forward(self, images: torch.Tensor, joints: torch.Tensor):
        from clfnet.models.grasp import predicted_present

        x = prepare_images(images, self.augment, train=False)
        joints = joints.double()
        if self.head == "thesis":
            out = self.net(x, siamese_descriptors(joints, self.dtheta).float())[:, 0].double()
            V, dV = out[:, 0], out[:, 1:]
            return V, dV, velocity_command(V.clamp(min=0), dV, MAX_SPEED)
        pred = self.net(x, joint_descriptor(joints).float())
        present = predicted_present(pred.logit)
        cubes = self.net.cube_poses(pred)
        r = cube_clf(joints, cubes, present, **self.clf_scales)
        return r.V, r.dV, velocity_command(r.V.clamp(min=0), r.dV, MAX_SPEED), cubes, present


def spec_of(module, dataset) -> dict:
    """What the pyfunc model's inputs and outputs are: the views, the image size, the outputs."""
    cam = dataset.sim.camera
    outputs = GRASP_OUTPUTS if module.hparams["head"] == "grasp" else THESIS_OUTPUTS
    return {
        "views": list(views_of(module.hparams["mode"])),
        "image_hw": [cam.height, cam.width],
        "outputs": list(outputs),
    }


def export_program(module, dataset):
    """The ``torch.export`` program of ``module``'s controller network, batch size dynamic."""
    network = ControllerNetwork(module.eval()).eval()
    spec = spec_of(module, dataset)
    height, width = spec["image_hw"]
    example = (
        torch.zeros(2, len(spec["views"]), height, width, 3, dtype=torch.uint8),
        torch.zeros(2, 6, dtype=torch.float64),
    )
    batch = torch.export.Dim("batch", min=1, max=4096)
    with torch.no_grad():
        return torch.export.export(network, example, dynamic_shapes=({0: batch}, {0: batch}))


def signature_of(spec: dict):
    """The pyfunc model's input and output signature (tensors, batch size free)."""
    import numpy as np
    from mlflow.models import ModelSignature
    from mlflow.types.schema import Schema, TensorSpec

    height, width = spec["image_hw"]
    inputs = [TensorSpec(np.dtype(np.uint8), (-1, height, width, 3), view) for view in spec["views"]]
    inputs.append(TensorSpec(np.dtype(np.float64), (-1, 6), "joints"))
    shapes = {"V": (-1,), "dV": (-1, 6), "velocity": (-1, 6), "cubes": (-1, 3, 7), "present": (-1, 3)}
    dtypes = {"present": np.dtype(bool)}
    outputs = [TensorSpec(dtypes.get(o, np.dtype(np.float64)), shapes[o], o) for o in spec["outputs"]]
    return ModelSignature(inputs=Schema(inputs), outputs=Schema(outputs))


def save_pyfunc(module, dataset, path: str | Path) -> Path:
    """The MLflow pyfunc model of ``module`` (a ``ClfLitModule`` trained on ``dataset``'s scene) at
    ``path``, which must not exist: ``MLmodel``, the code, ``network.pt2`` and ``spec.json``."""
    import mlflow.pyfunc

    program = export_program(module, dataset)
    spec = spec_of(module, dataset)
    with tempfile.TemporaryDirectory() as tmp:
        network, spec_file = Path(tmp) / "network.pt2", Path(tmp) / "spec.json"
        torch.export.save(program, network)
        spec_file.write_text(json.dumps(spec))
        mlflow.pyfunc.save_model(
            str(path),
            python_model=str(CODE),
            artifacts={"network": str(network), "spec": str(spec_file)},
            signature=signature_of(spec),
            pip_requirements=[
                f"torch=={torch.__version__.split('+')[0]}",
                "numpy",
                f"mlflow=={mlflow.__version__}",
            ],
        )
    return Path(path)
