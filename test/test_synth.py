"""`neuroloc synth`: determinism, projection geometry, the 7-Scenes layout and the bags it writes."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from msg_adapters.pose import matrix_to_quat, rotation_error_deg
from neuroloc_ros import bags
from neuroloc_ros.cli import main
from neuroloc_ros.data import open_dataset
from neuroloc_ros.synth.bag import START_NS

ROOT = Path(__file__).resolve().parents[1]


def synth(out: Path, *args: str) -> Path:
    assert main(["synth", str(out), *args]) == 0
    return out


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def read_rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def test_same_arguments_give_identical_files_and_another_seed_differs(tmp_path: Path):
    args = ("--frames", "3", "--size", "64x48", "--bag")
    first = tree_bytes(synth(tmp_path / "a", *args))
    second = tree_bytes(synth(tmp_path / "b", *args))
    other = tree_bytes(synth(tmp_path / "c", *args, "--seed", "1"))
    # The bag files are compared byte for byte too: rosbags writes no wall-clock time into them.
    assert "bags/seq-03/seq-03.mcap" in first
    assert first == second
    assert first.keys() == other.keys()
    for name in ("seq-01/frame-000000.color.png", "seq-03/frame-000002.pose.txt", "bags/seq-03/seq-03.mcap"):
        assert first[name] != other[name]


def _hue_distance(a: np.ndarray, b: float) -> np.ndarray:
    d = np.abs(a.astype(np.float64) - b) % 180.0
    return np.minimum(d, 180.0 - d)


def test_wall_markers_are_drawn_where_the_recorded_pose_and_intrinsics_project_them(tmp_path: Path):
    out = synth(tmp_path / "s", "--frames", "12", "--size", "160x120", "--train-sequences", "1")
    meta = json.loads((out / "synth.json").read_text())
    K = np.array(meta["intrinsics"]["K"])
    width, height = meta["width"], meta["height"]
    checked = 0
    for sequence in ("seq-01", "seq-02"):
        for frame in range(12):
            stem = out / sequence / f"frame-{frame:06d}"
            camera_to_world = np.loadtxt(f"{stem}.pose.txt")
            world_to_camera = np.linalg.inv(camera_to_world)
            hsv = cv2.cvtColor(read_rgb(Path(f"{stem}.color.png")), cv2.COLOR_RGB2HSV)
            for marker in meta["scene"]["markers"]:
                x, y, z = world_to_camera[:3, :3] @ np.array(marker["centre"]) + world_to_camera[:3, 3]
                if z < 0.3:
                    continue
                u, v = K[0, 0] * x / z + K[0, 2], K[1, 1] * y / z + K[1, 2]
                radius = K[0, 0] * marker["radius"] / z
                margin = radius + 3
                if not (margin <= u < width - margin and margin <= v < height - margin):
                    continue
                hue = cv2.cvtColor(np.uint8([[marker["colour"]]]), cv2.COLOR_RGB2HSV)[0, 0, 0]
                r0, r1 = int(v - margin), int(v + margin) + 1
                c0, c1 = int(u - margin), int(u + margin) + 1
                window = hsv[r0:r1, c0:c1]
                mine = (window[..., 1] > 200) & (_hue_distance(window[..., 0], hue) < 10)
                rows, cols = np.nonzero(mine)
                assert len(rows) > 0.5 * np.pi * radius**2, (
                    f"{stem}: marker {marker['colour']} not at ({u:.1f}, {v:.1f})"
                )
                # The disc's pixels centre on the projected centre (perspective shifts it far below 1 px).
                assert abs(cols.mean() + c0 - u) < 1.0
                assert abs(rows.mean() + r0 - v) < 1.0
                checked += 1
    assert checked >= 10


@pytest.mark.parametrize("hard_case", ["--textureless", "--repeated-texture"])
def test_layout_reads_back_with_the_7scenes_loader(tmp_path: Path, hard_case: str):
    out = synth(tmp_path / "s", "--frames", "4", "--size", "64x48", "--lighting-change", hard_case)
    train = open_dataset("7scenes", out, split="train")
    test = open_dataset("7scenes", out, split="test")
    assert train.sequences() == {"seq-01": 4, "seq-02": 4}
    assert test.sequences() == {"seq-03": 4}
    meta = json.loads((out / "synth.json").read_text())
    x0, x1, y0, y1 = meta["scene"]["camera_region"]
    z0, z1 = meta["scene"]["camera_height"]
    positions = np.concatenate([train.positions(), test.positions()])
    assert np.all((positions >= [x0, y0, z0]) & (positions <= [x1, y1, z1]))
    assert train.load_image(5).shape == (48, 64, 3)
    # Every sequence walks its own path through the same region.
    assert not np.allclose(train.positions()[:4], test.positions())
    assert len({json.dumps(v) for v in meta["lighting"].values()}) == 3
    assert meta["config"]["scene"][hard_case.removeprefix("--").replace("-", "_")] is True


@pytest.mark.parametrize(("storage", "image"), [("mcap", "compressed"), ("sqlite3", "raw")])
def test_bag_holds_images_camera_info_and_ground_truth_at_fixed_rate(
    tmp_path: Path, storage: str, image: str
):
    out = synth(
        tmp_path / "s",
        "--frames",
        "5",
        "--size",
        "64x48",
        "--bag",
        "--bag-sequences",
        "1",
        "3",
        "--bag-storage",
        storage,
        "--bag-image",
        image,
        "--fps",
        "20",
    )
    meta = json.loads((out / "synth.json").read_text())
    assert sorted(meta["bags"]) == ["bags/seq-01", "bags/seq-03"]
    bag = out / "bags" / "seq-03"
    image_type = bags.COMPRESSED_IMAGE if image == "compressed" else bags.IMAGE
    assert bags.bag_topics(bag) == {
        "/camera/image_raw": image_type,
        "/camera/camera_info": bags.CAMERA_INFO,
        "/ground_truth/pose": bags.POSE_STAMPED,
    }
    expected_stamps = [START_NS + i * 50_000_000 for i in range(5)]
    images = list(bags.iter_messages(bag, "/camera/image_raw"))
    infos = list(bags.iter_messages(bag, "/camera/camera_info"))
    poses = list(bags.iter_messages(bag, "/ground_truth/pose"))
    for messages in (images, infos, poses):
        assert [t for t, _ in messages] == expected_stamps
        assert [bags.stamp_ns(m) for _, m in messages] == expected_stamps
    for i, ((_, img), (_, info), (_, pose)) in enumerate(zip(images, infos, poses, strict=True)):
        stem = out / "seq-03" / f"frame-{i:06d}"
        png = read_rgb(Path(f"{stem}.color.png"))
        rgb = bags.rgb_of(img)
        if image == "raw":
            np.testing.assert_array_equal(rgb, png)
        else:
            assert np.abs(rgb.astype(int) - png).mean() < 6.0
        assert img.header.frame_id == info.header.frame_id == "camera_optical_frame"
        np.testing.assert_allclose(info.k.reshape(3, 3), meta["intrinsics"]["K"])
        assert (info.width, info.height) == (64, 48)
        assert pose.header.frame_id == "map"
        matrix = np.loadtxt(f"{stem}.pose.txt")
        position, orientation = bags.pose_of(pose)
        np.testing.assert_allclose(position, matrix[:3, 3], atol=1e-8)
        assert rotation_error_deg(orientation, matrix_to_quat(matrix[:3, :3])) < 1e-4


def sift_count(path: Path) -> int:
    return len(cv2.SIFT_create().detect(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)))


def test_photo_texture_keeps_the_room_and_paths_and_gives_local_features_to_every_surface(tmp_path: Path):
    args = ("--frames", "3", "--size", "320x240", "--train-sequences", "1", "--boxes", "2")
    plain, photo = synth(tmp_path / "plain", *args), synth(tmp_path / "photo", *args, "--photo-texture")
    meta = [json.loads((out / "synth.json").read_text()) for out in (plain, photo)]
    assert meta[0]["scene"] == meta[1]["scene"]
    assert meta[0]["lighting"] == meta[1]["lighting"]
    assert meta[1]["config"]["scene"]["photo_texture"] is True
    for split in ("train", "test"):
        frames = [open_dataset("7scenes", out, split=split).frames for out in (plain, photo)]
        assert [f.position.tolist() for f in frames[0]] == [f.position.tolist() for f in frames[1]]
    images = {out.name: sorted(out.glob("seq-*/*.color.png")) for out in (plain, photo)}
    counts = {name: [sift_count(f) for f in files] for name, files in images.items()}
    for photo_count, plain_count in zip(counts["photo"], counts["plain"], strict=True):  # the same view
        assert photo_count > max(500, 2.5 * plain_count), counts  # grain on walls, floor, ceiling, boxes


def test_bad_arguments_end_in_one_line_and_exit_2(tmp_path: Path):
    used = tmp_path / "used"
    used.mkdir()
    (used / "keep.txt").write_text("mine")
    for args, message in (
        ([str(used)], "exists and is not an empty folder"),
        ([str(tmp_path / "new"), "--bag", "--bag-sequences", "7"], "--bag-sequences [7]"),
        ([str(tmp_path / "new"), "--photo-texture", "--textureless"], "--photo-texture would break"),
    ):
        result = subprocess.run(
            [sys.executable, "-m", "neuroloc_ros.cli", "synth", *args, "--frames", "1", "--size", "16x16"],
            capture_output=True,
            text=True,
            cwd=ROOT,
            check=False,
        )
        assert result.returncode == 2
        assert result.stderr.strip().count("\n") == 0
        assert message in result.stderr
    assert (used / "keep.txt").read_text() == "mine"
    assert not (tmp_path / "new").exists()
