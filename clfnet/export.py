"""A trained controller as something anyone can load and call: its network exported with
``torch.export`` (the image preparation, the network, the exact cLf and the velocity command
through the table's barrier, in one graph, batch size free) and wrapped as an MLflow pyfunc
model (:mod:`clfnet.pyfunc_model`), which ``mlflow.pyfunc.load_model`` loads and ``mlflow models
serve`` serves without clfnet.

A head that sees the true state (``perception: true_state``) reads the simulator's cube poses,
which no camera gives: it is not exported (:class:`NotExportable`).
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import torch

from clfnet.control.barrier import TableBarrier
from clfnet.control.episode import EpisodeConfig
from clfnet.data.augment import AugmentConfig, prepare_images
from clfnet.kinematics import joint_descriptor, siamese_descriptors
from clfnet.lyapunov import cube_clf, velocity_command
from clfnet.sim.scene import views_of

CODE = Path(__file__).with_name("pyfunc_model.py")
GRASP_OUTPUTS = ("V", "dV", "velocity", "cubes", "present")
THESIS_OUTPUTS = ("V", "dV", "velocity")
#: The closed loop's episode settings: the velocity command's speed limit and the table's barrier.
EPISODE = EpisodeConfig()


class NotExportable(ValueError):
    """A checkpoint whose head needs what no exported network is given (the true cube poses)."""


class ControllerNetwork(torch.nn.Module):
    """uint8 images ``(N, V, H, W, 3)`` as the cameras give them and joints ``(N, 6)`` (rad) ->
    V ``(N,)``, dV ``(N, 6)``, the velocity command ``(N, 6)`` and, for the grasp head, the
    predicted cube poses ``(N, 3, 7)`` and presence ``(N, 3)``: what the closed loop computes at a
    step, for a batch. The command is the loop's: through the table's barrier (the default
    ``EpisodeConfig``'s, at ``dataset``'s table) where it is on."""

    def __init__(self, module, dataset):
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
        self.barrier = barrier_of(dataset)

    def command(self, V: torch.Tensor, dV: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
        velocity = velocity_command(V.clamp(min=0), dV, EPISODE.max_speed)
        return velocity if self.barrier is None else self.barrier(velocity, joints)[0]

    def forward(self, images: torch.Tensor, joints: torch.Tensor):
        from clfnet.models.grasp import predicted_present

        x = prepare_images(images, self.augment, train=False)
        joints = joints.double()
        if self.head == "thesis":
            out = self.net(x, siamese_descriptors(joints, self.dtheta).float())[:, 0].double()
            V, dV = out[:, 0], out[:, 1:]
            return V, dV, self.command(V, dV, joints)
        pred = self.net(x, joint_descriptor(joints).float())
        present = predicted_present(pred.logit)
        cubes = self.net.cube_poses(pred)
        r = cube_clf(joints, cubes, present, **self.clf_scales)
        return r.V, r.dV, self.command(r.V, r.dV, joints), cubes, present


def barrier_of(dataset) -> TableBarrier | None:
    """The closed loop's default barrier at ``dataset``'s table, or None where it is off."""
    if EPISODE.table_barrier <= 0:
        return None
    return TableBarrier.of(EPISODE, dataset.sim.scene.table_top_z, dataset.sampling.half_opening)


def spec_of(module, dataset) -> dict:
    """What the pyfunc model's inputs and outputs are: the views, the image size, the outputs, and
    the barrier its velocity passed (rate 1/s, margin and table height m; rate 0: none)."""
    cam = dataset.sim.camera
    outputs = GRASP_OUTPUTS if module.hparams["head"] == "grasp" else THESIS_OUTPUTS
    return {
        "views": list(views_of(module.hparams["mode"])),
        "image_hw": [cam.height, cam.width],
        "outputs": list(outputs),
        "table_barrier": {
            "rate": EPISODE.table_barrier,
            "margin": EPISODE.table_margin,
            "table_top_z": dataset.sim.scene.table_top_z,
        },
    }


def export_program(module, dataset):
    """The ``torch.export`` program of ``module``'s controller network, batch size dynamic."""
    network = ControllerNetwork(module.eval(), dataset).eval()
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
