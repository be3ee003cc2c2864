"""`robotcar` format: Oxford RobotCar in the AtLoc/MapNet layout.

Layout: `train_split.txt` / `test_split.txt` (one traversal a line, `#` comments), and per
traversal `stereo.timestamps` (`<microseconds> <chunk>`), `gps/ins.csv`, `vo/vo.csv` and the
Bayer GBRG images `stereo/centre/<microseconds>.png`, demosaiced on loading.

Poses (`robotcar_poses="ins"`): INS rows whose `ins_status` is `INS_SOLUTION_GOOD`, interpolated
at the stereo timestamps (linear position, slerp rotation) however far apart the good rows
around a frame are, as AtLoc does; frames outside the good rows' time span are dropped.
With `robotcar_poses="vo"`: the visual-odometry chain of `vo.csv` (each row the later frame's
pose in the earlier one's), anchored at the INS pose at the chain's start, interpolated alike.

World frame: east-north-up (REP 103), position (easting, northing, -down) in metres; AtLoc's
`pose_stats.txt` lists the same axes in the order (northing, easting, -down). The vehicle's
roll/pitch/yaw (x forward, y right, z down, in north-east-down) give the camera's optical
axes (x right, y down, z forward) with the camera at the INS position: the mounting offset
(extrinsics) is not shipped with this layout, and AtLoc uses the INS poses as they are.
Intrinsics: None (the images are not undistorted here).
"""

import csv
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from msg_adapters.pose import compose, interpolate_poses, matrix_to_quat, quat_multiply
from neuroloc_ros.data.base import Frame, PoseDataset, make_frame, parse_floats, read_lines
from neuroloc_ros.errors import NeuroLocError

SPLIT_FILES = {"train": "train_split.txt", "test": "test_split.txt"}
GOOD = "INS_SOLUTION_GOOD"
INS_COLUMNS = ("timestamp", "ins_status", "northing", "easting", "down", "roll", "pitch", "yaw")
VO_COLUMNS = ("source_timestamp", "destination_timestamp", "x", "y", "z", "roll", "pitch", "yaw")
ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""Columns: the optical x (right), y (down), z (forward) axes in vehicle axes (forward, right, down)."""

Poses = tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]


def euler_to_matrix(rpy: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotations (N, 3, 3) Rz(yaw) Ry(pitch) Rx(roll) of (N, 3) roll, pitch, yaw in radians."""
    roll, pitch, yaw = (rpy[:, i] for i in range(3))
    cr, sr, cp, sp, cy, sy = (
        np.cos(roll),
        np.sin(roll),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(yaw),
        np.sin(yaw),
    )
    return np.stack(
        [
            np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], axis=-1),
            np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], axis=-1),
            np.stack([-sp, cp * sr, cp * cr], axis=-1),
        ],
        axis=-2,
    )


def _read_csv(path: Path, columns: tuple[str, ...]) -> list[tuple[int, list[str]]]:
    """(line number, the named columns) of each data row of a CSV file with a header."""
    if not path.is_file():
        raise NeuroLocError(f"{path}: file not found")
    with path.open(newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader, [])
        missing = [c for c in columns if c not in header]
        if missing:
            raise NeuroLocError(f"{path}:1: header lacks column(s) {', '.join(missing)}")
        index = [header.index(c) for c in columns]
        rows = []
        for line, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != len(header):
                raise NeuroLocError(
                    f"{path}:{line}: expected {len(header)} comma-separated fields, got {len(row)}"
                )
            rows.append((line, [row[i] for i in index]))
    return rows


def _timestamp(text: str, path: Path, line: int) -> int:
    try:
        return int(text)
    except ValueError:
        raise NeuroLocError(f"{path}:{line}: {text!r} is not a timestamp in microseconds") from None


def read_ins(path: Path) -> Poses:
    """(times µs, ENU positions, world-from-vehicle quaternions) of the good INS rows, by time."""
    times, values = [], []
    for line, row in _read_csv(path, INS_COLUMNS):
        stamp = _timestamp(row[0], path, line)
        numbers = parse_floats(row[2:], 6, path, line)
        if row[1] == GOOD:
            times.append(stamp)
            values.append(numbers)
    if not times:
        raise NeuroLocError(f"{path}: no {GOOD} rows")
    order = np.argsort(times, kind="stable")
    table = np.asarray(values)[order]
    rotation = ENU_FROM_NED @ euler_to_matrix(table[:, 3:6])
    return np.asarray(times, dtype=np.int64)[order], table[:, :3] @ ENU_FROM_NED.T, matrix_to_quat(rotation)


def read_vo(path: Path, ins: Poses) -> Poses:
    """(times µs, ENU positions, world-from-vehicle quaternions) of the VO chain, from the INS pose."""
    rows = _read_csv(path, VO_COLUMNS)
    if not rows:
        raise NeuroLocError(f"{path}: no visual-odometry rows")
    origin = _timestamp(rows[0][1][1], path, rows[0][0])
    ins_times, ins_positions, ins_quats = ins
    start_position, start_quat = interpolate_poses(
        [origin - ins_times[0]], ins_times - ins_times[0], ins_positions, ins_quats
    )
    times = [origin] + [_timestamp(row[0], path, line) for line, row in rows]
    steps = np.stack([parse_floats(row[2:], 6, path, line) for line, row in rows])
    step_quats = matrix_to_quat(euler_to_matrix(steps[:, 3:6]))
    positions, quats = [start_position[0]], [start_quat[0]]
    for translation, rotation in zip(steps[:, :3], step_quats, strict=True):
        position, quat = compose(positions[-1], quats[-1], translation, rotation)
        positions.append(position)
        quats.append(quat)
    return np.asarray(times, dtype=np.int64), np.asarray(positions), np.asarray(quats)


def read_stereo_timestamps(path: Path) -> list[int]:
    """The frame times (µs) of a `stereo.timestamps` file."""
    stamps = []
    for line, text in read_lines(path):
        stamps.append(_timestamp(text.split()[0], path, line))
    return stamps


def _traversal_frames(directory: Path, poses: str) -> list[Frame]:
    ins = read_ins(directory / "gps" / "ins.csv")
    times, positions, quats = read_vo(directory / "vo" / "vo.csv", ins) if poses == "vo" else ins
    stamps = np.asarray(read_stereo_timestamps(directory / "stereo.timestamps"), dtype=np.int64)
    stamps = stamps[(stamps >= times[0]) & (stamps <= times[-1])]
    position, vehicle = interpolate_poses(stamps - times[0], times - times[0], positions, quats)
    optical = quat_multiply(vehicle, matrix_to_quat(BODY_FROM_OPTICAL))
    images = directory / "stereo" / "centre"
    return [
        make_frame(p, q, directory.name, int(t) * 1000, images / f"{t}.png")
        for t, p, q in zip(stamps, position, optical, strict=True)
    ]


class RobotCarDataset(PoseDataset):
    """RobotCar frames; images are Bayer GBRG and demosaiced."""

    def load_image(self, i: int) -> NDArray[np.uint8]:
        """The demosaiced RGB image of frame i."""
        path = self.frames[i].image
        if not path.is_file():
            raise NeuroLocError(f"{path}: image not found")
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2:
            raise NeuroLocError(f"{path}: not a single-channel Bayer image")
        return cv2.cvtColor(raw, cv2.COLOR_BayerGBRG2RGB)


def load(root: Path, split: str, *, robotcar_poses: str = "ins") -> RobotCarDataset:
    """Frames of the traversals the split file lists."""
    if robotcar_poses not in ("ins", "vo"):
        raise NeuroLocError(f"--robotcar-poses {robotcar_poses}: choose ins or vo")
    split_file = root / SPLIT_FILES[split]
    frames: list[Frame] = []
    for line, name in read_lines(split_file):
        directory = root / name
        if not directory.is_dir():
            raise NeuroLocError(f"{split_file}:{line}: traversal {name} has no directory {directory}")
        frames.extend(_traversal_frames(directory, robotcar_poses))
    return RobotCarDataset(name="robotcar", root=root, split=split, frames=frames)
