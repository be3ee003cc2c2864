"""`neuroloc saliency CHECKPOINT IMAGE... [-o DIR]`: where in the image the predicted pose looks.

For each image: the gradient of each of the six pose outputs (normalised position, log
quaternion) with respect to the input pixels, at full image resolution through the same resize,
centre crop and normalisation as the deployed model; its magnitude sqrt(sum over outputs and
colour channels of grad^2), smoothed with a Gaussian (sigma 2% of the short side), scaled to its
99th percentile and blended as a heat map over the image. Pixels outside the centre crop get
none. Works for every variant, so an ablation can be compared side by side.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

SUFFIX = "_saliency.png"


def saliency_map(net: object, rgb: np.ndarray, size: int, mean: list[float], std: list[float]) -> np.ndarray:
    """Smoothed gradient magnitude (H, W) in [0, 1] of the pose outputs of `net` for one image."""
    import cv2
    import torch

    from neuroloc_ros.model.preprocess import preprocess

    pixels = torch.from_numpy(rgb).float()[None].requires_grad_(True)
    out = net(preprocess(pixels, size, torch.tensor(mean), torch.tensor(std)))
    outputs = torch.cat([out["position"][0], out["rotation"][0]])
    power = torch.zeros(rgb.shape[:2])
    for k in range(len(outputs)):
        (grad,) = torch.autograd.grad(outputs[k], pixels, retain_graph=k + 1 < len(outputs))
        power += (grad[0] ** 2).sum(-1)
    magnitude = power.sqrt().numpy()
    sigma = 0.02 * min(rgb.shape[:2])
    smooth = cv2.GaussianBlur(magnitude, (0, 0), sigmaX=max(sigma, 0.5))
    top = float(np.percentile(smooth, 99))
    return np.clip(smooth / top, 0.0, 1.0) if top > 0 else smooth


def overlay(rgb: np.ndarray, heat: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """RGB uint8 image with the [0, 1] heat map blended over it (jet colours)."""
    import matplotlib

    colours = matplotlib.colormaps["jet"](heat)[..., :3] * 255.0
    return np.clip((1 - alpha) * rgb + alpha * colours, 0, 255).astype(np.uint8)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `neuroloc saliency`."""
    parser = subparsers.add_parser(
        "saliency",
        help="attention saliency maps of a checkpoint on images (PNG)",
        description="Write, per image, the smoothed gradient magnitude of the predicted pose with "
        "respect to the pixels, blended over the image as DIR/<name>_saliency.png.",
    )
    parser.add_argument("checkpoint", type=Path, metavar="CHECKPOINT", help="training checkpoint (.pt)")
    parser.add_argument("images", type=Path, nargs="+", metavar="IMAGE", help="image files")
    parser.add_argument("-o", "--out", type=Path, default=Path("out/saliency"), help="%(default)s")
    parser.set_defaults(func=_cmd_saliency)


def _cmd_saliency(args: argparse.Namespace) -> int:
    import cv2

    from neuroloc_ros.checkpoint import load_checkpoint
    from neuroloc_ros.data.base import read_image_file
    from neuroloc_ros.model import ModelConfig, build_model

    ckpt = load_checkpoint(args.checkpoint)
    cfg = ModelConfig.from_dict(ckpt.model_config)
    net = build_model(cfg)
    net.load_state_dict(ckpt.state_dict)
    net.eval()
    args.out.mkdir(parents=True, exist_ok=True)
    for path in args.images:
        rgb = read_image_file(path)
        heat = saliency_map(net, rgb, cfg.input_size, ckpt.normalization["mean"], ckpt.normalization["std"])
        target = args.out / f"{path.stem}{SUFFIX}"
        cv2.imwrite(str(target), cv2.cvtColor(overlay(rgb, heat), cv2.COLOR_RGB2BGR))
        print(target)
    return 0
