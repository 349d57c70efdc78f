import numpy as np
import pytest
import torch


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)


def random_cubes(gen, batch, n=3, dtype=torch.float64):
    """Cube poses (batch, n, 7) in front of the arm, random yaw, quaternions xyzw."""
    pos = torch.stack(
        [
            -0.35 - 0.4 * torch.rand(batch, n, generator=gen, dtype=dtype),
            -0.5 + torch.rand(batch, n, generator=gen, dtype=dtype),
            torch.full((batch, n), -0.05, dtype=dtype),
        ],
        -1,
    )
    yaw = (torch.rand(batch, n, generator=gen, dtype=dtype) * 2 - 1) * torch.pi
    zero = torch.zeros_like(yaw)
    quat = torch.stack([zero, zero, torch.sin(yaw / 2), torch.cos(yaw / 2)], -1)
    return torch.cat([pos, quat], -1)
