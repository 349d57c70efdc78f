"""A controller's network run by ONNX Runtime on the CPU, called as the PyTorch network is.

The network alone is exported (prepared images and the joint descriptor in; the grasp head's
presence logit, table position and yaw code, with keypoints also the points that placed the
table positions, with a tool keypoint also the tool points, or the thesis head's V and dV rows,
out), with the batch size free; the exact cLf of the predicted cubes stays in PyTorch in float64,
because ONNX Runtime's CPU provider has no float64 ``Atan`` (the yaw decode). At batch 1 on 2 cores it runs
the stereo grasp head's network in about half the time of eager PyTorch (``make bench-inference``),
and it agrees with it to about 1e-6 relative (float32 kernels summed in another order).

Only a network that sees images is exported: a true-state head reads the simulator's cubes.
The session is built where it is first called, with that process's torch thread count (a pool
worker sets its own; a change of it builds the session again), and is not pickled: a worker
rebuilds it from the ONNX bytes.
"""

from __future__ import annotations

import io
import warnings

import numpy as np
import torch

RUNTIMES = ("eager", "onnxruntime")


class _RawOutputs(torch.nn.Module):
    """The network with plain tensor outputs, as ONNX needs them."""

    def __init__(self, net, head: str):
        super().__init__()
        self.net, self.head = net, head

    def forward(self, images, descriptor):
        out = self.net(images, descriptor)
        if self.head == "thesis":
            return (out.float(),)
        raw = (out.logit.float(), out.xy.float(), out.yaw_code.float())
        if out.keypoints is None:
            return raw
        # The points that placed the table positions: what recast turns and triangulate meets.
        placed = out.refined if out.refined is not None else out.keypoints
        return (*raw, placed.float()) + (() if out.tool is None else (out.tool.float(),))


class OnnxRuntimeNetwork(torch.nn.Module):
    """``net`` (a ``GraspRegressor`` or ``ClfRegressor`` of ``head``, seeing ``views`` images of
    ``size`` pixels square) exported to ONNX; calling it runs ONNX Runtime. ``cube_poses`` and
    ``geometry`` are the PyTorch network's."""

    def __init__(self, net, head: str, views: int, size: int):
        super().__init__()
        if net.perception != "images":
            raise ValueError(
                f"runtime onnxruntime runs a network that sees images; this {head} head has perception "
                f"{net.perception} (the simulator's cubes), so it runs eager"
            )
        self.net, self.head = net, head
        rows = 7 if head == "thesis" else None  # the thesis head's Siamese rows
        images = torch.zeros(2, views, 3, size, size)
        descriptor = torch.zeros((2, rows, 72) if rows else (2, 72))
        batch = torch.export.Dim("batch", min=1, max=1024)
        buffer = io.BytesIO()
        with warnings.catch_warnings():  # the exporter's notes on its own internals
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                _RawOutputs(net, head).eval(),
                (images, descriptor),
                dynamo=True,
                dynamic_shapes=({0: batch}, {0: batch}),
                verbose=False,
            )
        program.save(buffer)
        self.onnx = buffer.getvalue()
        self._session, self._session_threads = None, None

    def __getstate__(self):
        return {**self.__dict__, "_session": None}  # a session is not pickled: rebuilt where it runs

    @property
    def perception(self) -> str:
        return self.net.perception

    @property
    def geometry(self):
        return self.net.geometry

    def cube_poses(self, pred, **kwargs):
        return self.net.cube_poses(pred, **kwargs)

    def recast(self, pred, corrections=None, heights=None):
        return self.net.recast(pred, corrections, heights)

    def triangulate(self, keypoints):
        return self.net.triangulate(keypoints)

    def tool_rotations(self, tool, tcp):
        return self.net.tool_rotations(tool, tcp)

    def tool_rays(self, tool, tcp):
        return self.net.tool_rays(tool, tcp)

    def session(self):
        threads = torch.get_num_threads()
        if self._session is None or self._session_threads != threads:
            import onnxruntime

            options = onnxruntime.SessionOptions()
            options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
            self._session = onnxruntime.InferenceSession(
                self.onnx, options, providers=["CPUExecutionProvider"]
            )
            self._session_threads = threads
        return self._session

    def forward(self, images, descriptor, cubes=None, present=None):
        from clfnet.models.grasp import GraspPrediction

        session = self.session()
        images_name, descriptor_name = (i.name for i in session.get_inputs())
        feed = {images_name: images.float().cpu().numpy(), descriptor_name: descriptor.float().cpu().numpy()}
        outs = [torch.from_numpy(np.asarray(o)) for o in session.run(None, feed)]
        if self.head == "thesis":
            return outs[0]
        pred = GraspPrediction(*outs[:3])
        if len(outs) == 3:
            return pred
        placed = {"refined" if self.net.refine else "keypoints": outs[3]}
        return pred._replace(tool=outs[4] if len(outs) == 5 else None, **placed)
