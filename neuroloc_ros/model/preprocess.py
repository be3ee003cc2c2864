"""Image preprocessing shared by training and the exported module (TorchScript-compatible)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from neuroloc_ros.model.config import IMAGENET_MEAN, IMAGENET_STD

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "preprocess", "resize_center_crop"]


def resize_center_crop(images: Tensor, size: int) -> Tensor:
    """Float images (B, 3, H, W) -> (B, 3, size, size): short side resized (antialiased), center crop."""
    h, w = images.shape[-2], images.shape[-1]
    short = min(h, w)
    nh = max(size, (h * size + short // 2) // short)
    nw = max(size, (w * size + short // 2) // short)
    if nh != h or nw != w:
        images = F.interpolate(images, size=[nh, nw], mode="bilinear", align_corners=False, antialias=True)
    top = (nh - size) // 2
    left = (nw - size) // 2
    return images[:, :, top : top + size, left : left + size]


def preprocess(rgb: Tensor, size: int, mean: Tensor, std: Tensor) -> Tensor:
    """uint8 RGB (B, H, W, 3) -> normalised float (B, 3, size, size); mean/std (3,) in 0..1 units."""
    x = rgb.permute(0, 3, 1, 2).to(torch.float32) / 255.0
    x = resize_center_crop(x, size)
    return (x - mean.view(1, 3, 1, 1)) / std.view(1, 3, 1, 1)
