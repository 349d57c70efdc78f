"""Probe (issue 34, part 2): the grasp head's network (configs/learn-grasp.yaml, random weights) in
ONNX Runtime against eager PyTorch, batch 1 and 8, 1 and 2 threads, and how far their outputs
differ. Its raw outputs (presence logit, table position, yaw code) only: ONNX Runtime 1.32's CPU
provider has no float64 Atan for the exact cLf's yaw decode, which stays in torch.

ONNX Runtime is not a dependency of clfnet yet; run it with the packages beside the venv:

    .venv/bin/python -m pip install --target /tmp/ortpkgs onnx onnxruntime onnxscript
    rm -rf /tmp/ortpkgs/numpy* /tmp/ortpkgs/sympy* /tmp/ortpkgs/mpmath* /tmp/ortpkgs/packaging*
    PYTHONPATH=/tmp/ortpkgs .venv/bin/python notebooks/onnx_runtime_probe.py

Prints a row per (threads, batch): eager ms, ONNX Runtime ms, ONNX Runtime ms per observation,
the largest relative difference of the outputs.
"""

import warnings

import numpy as np
import torch

from clfnet.bench import best_of
from clfnet.data.config import DatasetConfig
from clfnet.lit.config import load_config
from clfnet.lit.module import ClfLitModule
from clfnet.sim.scene import CameraConfig, SimConfig


class RawOutputs(torch.nn.Module):
    """The grasp head's network: prepared images and the joint descriptor -> logit, xy, yaw code."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, images, descriptor):
        pred = self.net(images, descriptor)
        return pred.logit.float(), pred.xy.float(), pred.yaw_code.float()


def main() -> None:
    import onnxruntime as ort

    warnings.filterwarnings("ignore")
    recipe = load_config("configs/learn-grasp.yaml", {"model": {"init": "none"}})
    dataset = DatasetConfig(samples=1, sim=SimConfig(camera=CameraConfig(width=256, height=192)))
    torch.manual_seed(0)
    raw = RawOutputs(ClfLitModule.from_config(recipe, dataset).eval().model).eval()
    example = (torch.zeros(2, 2, 3, 256, 256), torch.zeros(2, 72))
    batch = torch.export.Dim("batch", min=1, max=64)
    torch.onnx.export(raw, example, dynamo=True, dynamic_shapes=({0: batch}, {0: batch})).save(
        "/tmp/raw.onnx"
    )
    gen = torch.Generator().manual_seed(0)
    print(
        "| threads | batch | eager ms | ONNX Runtime ms | ONNX Runtime ms per observation | largest relative difference |"
    )
    print("|---|---|---|---|---|---|")
    for threads in (1, 2):
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        session = ort.InferenceSession("/tmp/raw.onnx", options, providers=["CPUExecutionProvider"])
        names = [i.name for i in session.get_inputs()]
        torch.set_num_threads(threads)
        for size in (1, 8):
            x, d = torch.randn(size, 2, 3, 256, 256, generator=gen), torch.randn(size, 72, generator=gen)
            feed = {names[0]: x.numpy(), names[1]: d.numpy()}
            with torch.no_grad():
                want = raw(x, d)
                eager = best_of(lambda x=x, d=d: raw(x, d), repeats=10)
            got = session.run(None, feed)
            difference = max(
                float(np.abs(g - w.numpy()).max() / np.abs(w.numpy()).max())
                for g, w in zip(got, want, strict=True)
            )
            seconds = best_of(lambda feed=feed, session=session: session.run(None, feed), repeats=10)
            print(
                f"| {threads} | {size} | {1000 * eager:.1f} | {1000 * seconds:.1f} | {1000 * seconds / size:.1f} "
                f"| {difference:.1e} |"
            )


if __name__ == "__main__":
    main()
