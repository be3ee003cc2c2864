"""Image transforms in torch, per image (uint8) and per batch (float), without torchvision.

Per image (in the loader): `resize_short_edge` then `random_crop` (training) or `center_crop`
(validation), giving uint8 CHW tensors. Per batch (on the training device): `to_unit` scales to
[0, 1], `color_jitter` draws brightness, contrast, saturation and hue factors per image (applied in
that order, torchvision's ranges: factors in [max(0, 1 - x), 1 + x], hue shift in [-h, h] turns),
`normalize` subtracts the mean and divides by the deviation per channel.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

_GREY = (0.299, 0.587, 0.114)


def resize_short_edge(rgb: np.ndarray, size: int) -> Tensor:
    """HxWx3 uint8 array -> 3xH'xW' uint8 tensor whose short side is `size`.

    The same antialiased bilinear resize as the exported model's `resize_center_crop`, so a
    centre crop of this image is what the deployed model sees (up to uint8 rounding).
    """
    image = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)
    h, w = image.shape[-2:]
    short = min(h, w)
    nh = max(size, (h * size + short // 2) // short)
    nw = max(size, (w * size + short // 2) // short)
    if (nh, nw) == (h, w):
        return image.contiguous()
    x = F.interpolate(
        image[None].float(), size=[nh, nw], mode="bilinear", align_corners=False, antialias=True
    )
    return x[0].round_().clamp_(0, 255).to(torch.uint8)


def random_crop(image: Tensor, size: int, rng: np.random.Generator) -> Tensor:
    """A size x size crop of a CxHxW tensor at an offset drawn from rng."""
    _, h, w = image.shape
    top = int(rng.integers(0, h - size + 1))
    left = int(rng.integers(0, w - size + 1))
    return image[:, top : top + size, left : left + size]


def center_crop(image: Tensor, size: int) -> Tensor:
    """The central size x size crop of a CxHxW tensor."""
    _, h, w = image.shape
    top, left = (h - size) // 2, (w - size) // 2
    return image[:, top : top + size, left : left + size]


def to_unit(batch: Tensor) -> Tensor:
    """uint8 Bx3xHxW -> float32 in [0, 1]."""
    return batch.float().div_(255.0)


def normalize(batch: Tensor, mean: Sequence[float], std: Sequence[float]) -> Tensor:
    """(x - mean) / std per channel of a Bx3xHxW float batch."""
    m = torch.tensor(mean, dtype=batch.dtype, device=batch.device).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=batch.dtype, device=batch.device).view(1, 3, 1, 1)
    return (batch - m) / s


def _grey(batch: Tensor) -> Tensor:
    w = torch.tensor(_GREY, dtype=batch.dtype, device=batch.device).view(1, 3, 1, 1)
    return (batch * w).sum(1, keepdim=True)


def _factors(n: int, amount: float, generator: torch.Generator, device: torch.device) -> Tensor:
    low = max(0.0, 1.0 - amount)
    u = torch.rand(n, generator=generator).to(device)
    return (low + u * (1.0 + amount - low)).view(n, 1, 1, 1)


def color_jitter(batch: Tensor, jitter: Sequence[float], generator: torch.Generator) -> Tensor:
    """Random brightness, contrast, saturation, hue per image of a [0, 1] Bx3xHxW batch."""
    brightness, contrast, saturation, hue = jitter
    n, device = batch.shape[0], batch.device
    out = batch
    if brightness > 0:
        out = (out * _factors(n, brightness, generator, device)).clamp_(0, 1)
    if contrast > 0:
        mean = _grey(out).mean(dim=(2, 3), keepdim=True)
        f = _factors(n, contrast, generator, device)
        out = (f * out + (1 - f) * mean).clamp_(0, 1)
    if saturation > 0:
        f = _factors(n, saturation, generator, device)
        out = (f * out + (1 - f) * _grey(out)).clamp_(0, 1)
    if hue > 0:
        shift = ((torch.rand(n, generator=generator) * 2 - 1) * hue).to(device).view(n, 1, 1)
        h, s, v = rgb_to_hsv(out).unbind(1)
        out = hsv_to_rgb(torch.stack([(h + shift) % 1.0, s, v], dim=1))
    return out


def rgb_to_hsv(rgb: Tensor) -> Tensor:
    """Bx3xHxW RGB in [0, 1] -> HSV with hue in [0, 1) turns."""
    r, g, b = rgb.unbind(1)
    v, _ = rgb.max(1)
    c = v - rgb.min(1).values
    safe_c = torch.where(c > 0, c, torch.ones_like(c))
    s = torch.where(v > 0, c / torch.where(v > 0, v, torch.ones_like(v)), torch.zeros_like(v))
    h = torch.where(
        v == r, ((g - b) / safe_c) % 6.0, torch.where(v == g, (b - r) / safe_c + 2.0, (r - g) / safe_c + 4.0)
    )
    h = torch.where(c > 0, h / 6.0, torch.zeros_like(h)) % 1.0
    return torch.stack([h, s, v], dim=1)


def hsv_to_rgb(hsv: Tensor) -> Tensor:
    """Inverse of rgb_to_hsv."""
    h, s, v = hsv.unbind(1)
    k = torch.stack([(5.0 + h * 6.0) % 6.0, (3.0 + h * 6.0) % 6.0, (1.0 + h * 6.0) % 6.0], dim=1)
    weight = torch.clamp(torch.minimum(k, 4.0 - k), 0.0, 1.0)
    return v.unsqueeze(1) - (v * s).unsqueeze(1) * weight
