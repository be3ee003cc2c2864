"""`7scenes` format: Microsoft 7-Scenes, one scene directory per dataset.

Layout: `TrainSplit.txt` / `TestSplit.txt` with `sequenceN` lines naming `seq-0N/`, each holding
`frame-XXXXXX.color.png` (or `.jpg`) and `frame-XXXXXX.pose.txt`, a 4x4 camera-to-world matrix
in metres with the camera in the optical frame (x right, y down, z forward). Intrinsics are the
dataset's stated focal length 585 px and principal point (320, 240) at 640 x 480, or the `K` of
`synth.json` beside the split files for scenes `neuroloc synth` rendered; timestamps are the
frame number at a nominal 30 Hz.
"""

import json
import re
from pathlib import Path

import numpy as np

from neuroloc_ros.data.base import (
    NOMINAL_FRAME_NS,
    Frame,
    PoseDataset,
    make_frame,
    parse_floats,
    read_lines,
    rotation_to_quat,
)
from neuroloc_ros.errors import NeuroLocError, first_line

INTRINSICS = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
SPLIT_FILES = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}
MAX_SYNTH_JSON_BYTES = 1 << 20
_SEQUENCE = re.compile(r"sequence(\d+)", re.IGNORECASE)


def read_pose_matrix(path: Path) -> np.ndarray:
    """The 4x4 matrix of a pose file, or an error naming the file and line."""
    rows = read_lines(path)
    if len(rows) != 4:
        raise NeuroLocError(f"{path}: expected 4 rows of a 4x4 matrix, found {len(rows)}")
    return np.stack([parse_floats(text.split(), 4, path, line) for line, text in rows])


def read_intrinsics(root: Path) -> np.ndarray:
    """The camera matrix of a rendered scene's `synth.json`, else the 7-Scenes one."""
    path = root / "synth.json"
    if not path.is_file():
        return INTRINSICS
    try:
        if path.stat().st_size > MAX_SYNTH_JSON_BYTES:
            raise NeuroLocError(f"{path}: {path.stat().st_size} bytes (at most {MAX_SYNTH_JSON_BYTES})")
        K = np.array(json.loads(path.read_text())["intrinsics"]["K"], dtype=np.float64)
    except RecursionError:
        raise NeuroLocError(f"{path}: nested too deeply to read") from None
    except (OSError, ValueError, KeyError, TypeError, OverflowError) as exc:  # OverflowError: 10**400
        raise NeuroLocError(f"{path}: no intrinsics K ({first_line(exc)})") from None
    if K.shape != (3, 3):
        raise NeuroLocError(f"{path}: intrinsics K is not 3x3")
    if not np.isfinite(K).all():
        raise NeuroLocError(f"{path}: intrinsics K is not finite")
    return K


def _sequence_frames(directory: Path, name: str, intrinsics: np.ndarray) -> list[Frame]:
    frames = []
    for pose_file in sorted(directory.glob("frame-*.pose.txt")):
        stem = pose_file.name.removesuffix(".pose.txt")
        matrix = read_pose_matrix(pose_file)
        image = directory / f"{stem}.color.png"
        if not image.exists() and (directory / f"{stem}.color.jpg").exists():
            image = directory / f"{stem}.color.jpg"
        number = int(stem.removeprefix("frame-"))
        depth = directory / f"{stem}.depth.png"
        frames.append(
            make_frame(
                matrix[:3, 3],
                rotation_to_quat(matrix[:3, :3], str(pose_file)),
                name,
                number * NOMINAL_FRAME_NS,
                image,
                intrinsics=intrinsics,
                depth=depth if depth.is_file() else None,
            )
        )
    if not frames:
        raise NeuroLocError(f"{directory}: no frame-*.pose.txt files")
    return frames


def load(root: Path, split: str) -> PoseDataset:
    """The frames of the sequences the split file lists."""
    split_file = root / SPLIT_FILES[split]
    frames: list[Frame] = []
    intrinsics = read_intrinsics(root)
    for line, text in read_lines(split_file):
        found = _SEQUENCE.fullmatch(text)
        if found is None:
            raise NeuroLocError(f"{split_file}:{line}: expected 'sequenceN', got {text!r}")
        name = f"seq-{int(found.group(1)):02d}"
        directory = root / name
        if not directory.is_dir():
            raise NeuroLocError(f"{split_file}:{line}: sequence {text} has no directory {directory}")
        frames.extend(_sequence_frames(directory, name, intrinsics))
    return PoseDataset(name="7scenes", root=root, split=split, frames=frames)
