"""`cambridge` format: Cambridge Landmarks (PoseNet), one scene directory per dataset.

`dataset_train.txt` / `dataset_test.txt` hold three header lines, then `path X Y Z W P Q R`
per image, `path` relative to the scene directory (`seq1/frame00001.png`; the first
component is the sequence).

Which way the rotation goes: the poses come from a VisualSFM reconstruction and keep its NVM
convention, camera centre plus the world-to-camera rotation. `X Y Z` is the camera centre in
world coordinates; `W P Q R` is the quaternion (w, x, y, z) of the rotation taking world
points into the camera frame (x right, y down, z forward). The camera-to-world orientation
stored in each Frame is therefore its conjugate. Evidence: the NVM format is documented as
"rotation (quaternion) from the world to the camera coordinate system and the camera position
in world coordinates" (Aachen day-night README, tsattler/visuallocalizationbenchmark#22);
feeding the quaternion in as camera-to-world gives large rotation errors
(vislearn/LessMore#2); and for ShopFacade `seq1/frame00001.png`, read world-to-camera, the
camera's down axis points to world -z and its forward axis is horizontal, with the camera
1.8 m up: an upright hand-held camera in a z-up model, which the other reading does not give.
Intrinsics vary per image in the reconstruction and are not in these files (None);
timestamps are the frame number at a nominal 30 Hz.
"""

import re
from pathlib import Path

from msg_adapters.pose import quat_conjugate
from neuroloc_ros.data.base import (
    NOMINAL_FRAME_NS,
    Frame,
    PoseDataset,
    make_frame,
    parse_floats,
    read_lines,
    unit_quat,
)
from neuroloc_ros.errors import NeuroLocError

SPLIT_FILES = {"train": "dataset_train.txt", "test": "dataset_test.txt"}
HEADER_LINES = 3
_NUMBER = re.compile(r"(\d+)(?!.*\d)")


def load(root: Path, split: str) -> PoseDataset:
    """The frames the split's pose file lists."""
    pose_file = root / SPLIT_FILES[split]
    frames: list[Frame] = []
    for line, text in read_lines(pose_file):
        if line <= HEADER_LINES:
            continue
        fields = text.split()
        if len(fields) != 8:
            raise NeuroLocError(f"{pose_file}:{line}: expected 'path X Y Z W P Q R', got {text!r}")
        values = parse_floats(fields[1:], 7, pose_file, line)
        relative = Path(fields[0])
        if len(relative.parts) < 2:
            raise NeuroLocError(f"{pose_file}:{line}: image path {fields[0]!r} has no sequence directory")
        number = _NUMBER.search(relative.stem)
        frames.append(
            make_frame(
                values[:3],
                quat_conjugate(unit_quat(values[3:], f"{pose_file}:{line}")),
                relative.parts[0],
                int(number.group(1)) * NOMINAL_FRAME_NS if number else len(frames) * NOMINAL_FRAME_NS,
                root / relative,
            )
        )
    return PoseDataset(name="cambridge", root=root, split=split, frames=frames)
