"""Batched image augmentation on the training device (SPEC §8).

One call transforms a whole batch of stereo pairs ``(B, V, 3, H, W)`` (V = 2 views, or 1 for
mono) with per-sample random parameters. Geometry and photometry are drawn once per sample and
shared by its views by default (independent draws would break the geometry the second camera
adds); both are configurable. Everything runs as tensor ops, so it runs on the GPU when the
batch is there; there is no per-image Python loop and no transform that silently applies to
the first image only.

Geometry (train and validation): pad ``pad_rows`` rows (scaled from the thesis's 20 rows of
768) at top and bottom, then resize the whole padded frame to ``size x size``. Training adds a
random rotation (+-3 degrees) and scale (0.95-1.05) about the image centre. The padded frame
is resized whole rather than centre-cropped: a 4:3 crop would cut off the sides of the cube
workspace. Photometry (training only): brightness, contrast, saturation and hue, each at most
10 %.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
THESIS_PAD_ROWS, THESIS_HEIGHT = 20, 768


@dataclass(frozen=True)
class AugmentConfig:
    size: int = 224  # network input, square
    rotation_deg: float = 3.0
    scale: tuple[float, float] = (0.95, 1.05)
    brightness: float = 0.1
    contrast: float = 0.1
    saturation: float = 0.1
    hue: float = 0.1  # fraction of the hue circle
    share_geometry: bool = True  # one draw per stereo pair
    share_photometric: bool = True


def _draw(shape, low, high, generator, device):
    return torch.rand(shape, generator=generator, device=device) * (high - low) + low


def pad_rows(height: int) -> int:
    """Rows padded at the top and at the bottom of an image ``height`` rows high (the thesis's 20 of 768)."""
    return round(THESIS_PAD_ROWS * height / THESIS_HEIGHT)


def geometry(images: torch.Tensor, size: int, angle: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Pad, rotate/scale about the centre and resize ``(N, 3, H, W)`` to ``(N, 3, size, size)``.

    ``angle`` (rad) and ``scale`` are ``(N,)``. One ``affine_grid`` + ``grid_sample``.
    """
    n, _, h, w = images.shape
    pad = pad_rows(h)
    # Normalised output coordinates span the padded frame: y reaches (h + 2 pad) / h of the image.
    stretch = (h + 2 * pad) / h
    cos, sin = torch.cos(angle) / scale, torch.sin(angle) / scale
    aspect = w / h  # rotate in pixel units, not in the anisotropic normalised square
    theta = torch.zeros(n, 2, 3, dtype=images.dtype, device=images.device)
    theta[:, 0, 0] = cos
    theta[:, 0, 1] = -sin * stretch / aspect
    theta[:, 1, 0] = sin * aspect
    theta[:, 1, 1] = cos * stretch
    return F.grid_sample(
        images, affine_grid(theta, size), mode="bilinear", padding_mode="zeros", align_corners=False
    )


def affine_grid(theta: torch.Tensor, size: int) -> torch.Tensor:
    """``F.affine_grid(theta, (N, C, size, size), align_corners=False)``, as the sum of one term
    along x and one along y: a third of its time on the CPU, where it multiplies every pixel's
    coordinates by a 3x2 matrix."""
    line = (torch.arange(size, dtype=theta.dtype, device=theta.device) * 2 + 1) / size - 1
    along_x = (theta[:, :, 0, None] * line).transpose(1, 2)  # (N, size, 2)
    along_y = (theta[:, :, 1, None] * line + theta[:, :, 2, None]).transpose(1, 2)
    return along_x[:, None] + along_y[:, :, None]


#: Rec. 601 luma of linear RGB, and RGB to YIQ (whose first row it is): the grey and the hue.
LUMA = (0.299, 0.587, 0.114)
TO_YIQ = (LUMA, (0.596, -0.274, -0.322), (0.211, -0.523, 0.312))


def hue_matrices(turn: torch.Tensor, dtype=torch.float32) -> torch.Tensor:
    """``(N, 3, 3)`` RGB matrices that rotate the chroma plane (I, Q of YIQ) by ``turn`` of a
    full circle each: a hue shift keeping luma."""
    to_yiq = torch.tensor(TO_YIQ, dtype=torch.float64, device=turn.device)
    angle = 2 * math.pi * turn.double()
    rotation = torch.zeros(len(turn), 3, 3, dtype=torch.float64, device=turn.device)
    rotation[:, 0, 0] = 1
    rotation[:, 1, 1], rotation[:, 1, 2] = torch.cos(angle), -torch.sin(angle)
    rotation[:, 2, 1], rotation[:, 2, 2] = torch.sin(angle), torch.cos(angle)
    return (torch.linalg.inv(to_yiq) @ rotation @ to_yiq).to(dtype)


def _grey(x: torch.Tensor) -> torch.Tensor:
    """The luma ``(N, 1, H, W)`` of ``(N, 3, H, W)``, in three passes (an einsum over the channels
    is four times slower on the CPU)."""
    grey = x[:, :1] * LUMA[0]
    return grey.add_(x[:, 1:2], alpha=LUMA[1]).add_(x[:, 2:], alpha=LUMA[2])


def photometric(x, brightness, contrast, saturation, hue) -> torch.Tensor:
    """Colour jitter of ``(N, 3, H, W)`` in [0, 1] with per-image factors ``(N,)``, clamped to
    [0, 1] after each of its four steps: brightness scales; contrast and saturation blend with
    the image's mean grey and each pixel's grey; the hue turns the chroma plane.

    Each step is one pass over the pixels, in place on the first step's copy (``x`` is left as
    it is), and the hue one 3x3 matrix per image: written as four steps of temporaries, the
    augmentation of a 512 input cost as much as its training step on two cores."""
    n, _, h, w = x.shape

    def per_image(factor):
        return factor.to(x.dtype)[:, None, None, None]

    x = (x * per_image(brightness)).clamp_(0, 1)
    mean_grey = (x.mean((2, 3)) @ torch.tensor(LUMA, dtype=x.dtype, device=x.device))[:, None, None, None]
    c = per_image(contrast)
    x = x.mul_(c).add_((1 - c) * mean_grey).clamp_(0, 1)
    s = per_image(saturation)
    grey = _grey(x)
    x = x.mul_(s).add_(grey.mul_(1 - s)).clamp_(0, 1)
    turned = torch.bmm(hue_matrices(hue, x.dtype), x.reshape(n, 3, h * w))
    return turned.reshape(n, 3, h, w).clamp_(0, 1)


def normalise(x: torch.Tensor) -> torch.Tensor:
    mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device)[:, None, None]
    std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device)[:, None, None]
    return (x - mean).div_(std)


def prepare_images(
    images: torch.Tensor, config: AugmentConfig, train: bool, generator: torch.Generator | None = None
) -> torch.Tensor:
    """uint8 ``(B, V, H, W, 3)`` (as stored) to normalised float ``(B, V, 3, size, size)``.

    ``train=False`` applies only the deterministic pad-and-resize.
    """
    b, v, h, w, _ = images.shape
    dev = images.device
    x = images.permute(0, 1, 4, 2, 3).float().div_(255).reshape(b * v, 3, h, w)
    if not train:
        ones = torch.ones(b * v, device=dev)
        return normalise(geometry(x, config.size, ones * 0, ones)).reshape(b, v, 3, config.size, config.size)

    def sample(low, high, shared):
        """``(B * V,)`` parameters: one draw per sample repeated over its views, or one per view."""
        return _draw((b, 1) if shared else (b, v), low, high, generator, dev).expand(b, v).reshape(b * v)

    rot = math.radians(config.rotation_deg)
    angle = sample(-rot, rot, config.share_geometry)
    scale = sample(*config.scale, config.share_geometry)
    x = geometry(x, config.size, angle, scale)
    shared = config.share_photometric
    x = photometric(
        x,
        sample(1 - config.brightness, 1 + config.brightness, shared),
        sample(1 - config.contrast, 1 + config.contrast, shared),
        sample(1 - config.saturation, 1 + config.saturation, shared),
        sample(-config.hue, config.hue, shared),
    )
    return normalise(x).reshape(b, v, 3, config.size, config.size)
