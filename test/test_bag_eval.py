"""`neuroloc bag-eval`: report, prediction bag, stamp matching and bad input, on real bags."""

import json
from pathlib import Path

import numpy as np
import pytest

from neuroloc_ros import bags
from neuroloc_ros.cli import main
from neuroloc_ros.data import bag as bag_dataset
from neuroloc_ros.modelfile.localizer import Localizer

T0 = 1_700_000_000_000_000_000
PERIOD = 100_000_000
IMAGE_TOPIC = "/camera/image_raw"
GT_TOPIC = "/ground_truth/pose"


def frame_rgb(i: int, height: int = 48, width: int = 64) -> np.ndarray:
    """A distinct textured image per frame."""
    rng = np.random.default_rng(i)
    return rng.integers(0, 256, (height, width, 3), dtype=np.uint8)


def true_pose(t_ns: int) -> tuple[np.ndarray, np.ndarray]:
    s = (t_ns - T0) / 1e9
    yaw = 0.3 * s
    return np.array([s, 0.5 * np.sin(s), 1.0]), np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def write_bag(
    path: Path,
    *,
    frames: int = 12,
    storage: str = "mcap",
    compressed: bool = False,
    gt: bool = True,
    gt_offset_ns: int = 25_000_000,
    gt_gap: tuple[int, ...] = (),
    size: tuple[int, int] = (48, 64),
) -> Path:
    """Images every 100 ms on IMAGE_TOPIC; ground truth on GT_TOPIC every 50 ms from one period
    before the first image, shifted by `gt_offset_ns`, without the samples numbered in `gt_gap`.
    Bag time = header stamp + 2 ms."""
    image_type = bags.COMPRESSED_IMAGE if compressed else bags.IMAGE
    with bags.BagWriter(path, storage) as bag:
        bag.add_topic(IMAGE_TOPIC, image_type)
        if gt:
            bag.add_topic(GT_TOPIC, bags.POSE_STAMPED)
        for k in range(-2, 2 * frames):
            stamp = T0 + k * PERIOD // 2
            if k >= 0 and k % 2 == 0:
                rgb = frame_rgb(k // 2, *size)
                msg = (
                    bags.compressed_image_msg(rgb, stamp, "camera", "png")
                    if compressed
                    else bags.image_msg(rgb, stamp, "camera")
                )
                bag.write(IMAGE_TOPIC, stamp + 2_000_000, msg)
            if gt and k not in gt_gap:
                gt_stamp = stamp + gt_offset_ns
                position, orientation = true_pose(gt_stamp)
                pose = bags.pose_stamped_msg(position, orientation, gt_stamp, "map")
                bag.write(GT_TOPIC, gt_stamp + 2_000_000, pose)
    return path


def read_tum(path: Path) -> np.ndarray:
    return np.loadtxt(path, ndmin=2)


def run(argv: list[str]) -> int:
    return main([*argv, "--quiet"])


def test_report_and_prediction_bag(tmp_path: Path, tiny_model: Path) -> None:
    bag = write_bag(tmp_path / "bag", compressed=True, gt_gap=(10, 11))
    out = tmp_path / "out"
    assert (
        run(["bag-eval", str(bag), "--model", str(tiny_model), "--out", str(out), "--batch-size", "5"]) == 0
    )
    for name in ("report.json", "per_frame.csv", "pred.tum", "gt.tum", "report.png", "table.txt"):
        assert (out / name).is_file(), name

    # Ground truth is matched exactly as the bag dataset matches it (frames 5 and 6 lack a sample).
    dataset = bag_dataset.load(bag, "test", image_topic=IMAGE_TOPIC, gt_topic=GT_TOPIC)
    gt = read_tum(out / "gt.tum")
    assert len(gt) == len(dataset) == 10
    np.testing.assert_allclose(gt[:, 1:4], dataset.positions(), atol=1e-6)
    expected_seconds = [f.timestamp_ns / 1e9 for f in dataset.frames]
    np.testing.assert_allclose(gt[:, 0], expected_seconds, rtol=0, atol=1e-9)
    import json

    report = json.loads((out / "report.json").read_text())
    method = next(iter(report["methods"].values()))
    assert method["frames"] == 10
    assert report["meta"]["skipped_without_ground_truth"] == 2
    assert report["meta"]["images"] == 12

    # The predictions are the bare model's on the decoded images.
    localizer = Localizer(tiny_model)
    localizer.set_online_memory(False)
    images = [bags.rgb_of(m) for _, m in bags.iter_messages(bag, IMAGE_TOPIC)]
    bare = localizer.predict(np.stack(images))
    matched = [i for i in range(12) if i not in (5, 6)]
    pred = read_tum(out / "pred.tum")
    np.testing.assert_allclose(pred[:, 1:4], bare.position[matched], atol=1e-5)

    # The prediction bag: every image's pose on /neuroloc/pose at its source stamp, plus the ground truth.
    pred_bag = out / "predictions"
    assert bags.bag_topics(pred_bag) == {
        "/neuroloc/pose": bags.POSE_STAMPED,
        GT_TOPIC: bags.POSE_STAMPED,
    }
    poses = [msg for _, msg in bags.iter_messages(pred_bag, "/neuroloc/pose")]
    assert [bags.stamp_ns(m) for m in poses] == [T0 + i * PERIOD for i in range(12)]
    assert {m.header.frame_id for m in poses} == {"map"}
    positions = np.stack([bags.pose_of(m)[0] for m in poses])
    np.testing.assert_allclose(positions, bare.position, atol=1e-5)
    assert len(list(bags.iter_messages(pred_bag, GT_TOPIC))) == 2 * 12 + 2 - 2


def test_missing_topics_list_the_bags_topics(
    tmp_path: Path, tiny_model: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = write_bag(tmp_path / "bag", frames=2)
    out = str(tmp_path / "out")
    assert run(["bag-eval", str(bag), "--model", str(tiny_model), "--image-topic", "/cam", "--out", out]) == 2
    err = capsys.readouterr().err
    listing = f"{IMAGE_TOPIC} (sensor_msgs/msg/Image), {GT_TOPIC} (geometry_msgs/msg/PoseStamped)"
    assert f"no topic /cam; the bag has: {listing}" in err
    assert err.count("\n") == 1
    assert run(["bag-eval", str(bag), "--model", str(tiny_model), "--gt-topic", "/odom", "--out", out]) == 2
    assert (
        f"no topic /odom; the bag has: {IMAGE_TOPIC} (sensor_msgs/msg/Image), {GT_TOPIC}"
        in capsys.readouterr().err
    )


def test_bag_without_ground_truth_still_predicts(
    tmp_path: Path, tiny_model: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = write_bag(tmp_path / "bag", frames=5, gt=False, storage="sqlite3")
    out = tmp_path / "out"
    assert run(["bag-eval", str(bag), "--model", str(tiny_model), "--out", str(out)]) == 0
    assert f"metrics skipped: the bag has no {GT_TOPIC} (topics: {IMAGE_TOPIC})" in capsys.readouterr().out
    assert len(read_tum(out / "pred.tum")) == 5
    assert not (out / "report.json").exists()
    assert len(list(bags.iter_messages(out / "predictions", "/neuroloc/pose"))) == 5


def test_truncated_bag_reports_the_frames_before_the_cut(
    tmp_path: Path, tiny_model: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # 230 kB images: the 1 MB chunks of the mcap writer hold 4 or 5 frames each.
    bag = write_bag(tmp_path / "bag", frames=12, size=(240, 320))
    mcap = bag / "bag.mcap"
    whole = mcap.read_bytes()
    mcap.write_bytes(whole[: len(whole) * 2 // 3])
    out = tmp_path / "out"
    assert run(["bag-eval", str(bag), "--model", str(tiny_model), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert f"{bag}: bag is corrupt or truncated (mcap file cut off inside a record" in err
    import json

    report = json.loads((out / "report.json").read_text())
    frames = next(iter(report["methods"].values()))["frames"]
    assert 0 < frames < 12
    assert f"report of the {report['meta']['images']} images before it in {out}" in err
    assert report["meta"]["damage"].startswith(f"{bag}: bag is corrupt or truncated")


def test_unservable_input_says_why(
    tmp_path: Path, tiny_model: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    depth = tmp_path / "depth"
    types = bags.typestore().types
    with bags.BagWriter(depth) as bag:
        bag.add_topic(IMAGE_TOPIC, bags.IMAGE)
        msg = bags.image_msg(frame_rgb(0), T0, "camera")
        msg = types[bags.IMAGE](
            header=msg.header,
            height=4,
            width=4,
            encoding="32FC1",
            is_bigendian=0,
            step=16,
            data=np.zeros(64, np.uint8),
        )
        bag.write(IMAGE_TOPIC, T0, msg)
    out = str(tmp_path / "out")
    assert run(["bag-eval", str(depth), "--model", str(tiny_model), "--out", out]) == 2
    err = capsys.readouterr().err
    assert f"{depth}: {IMAGE_TOPIC}: the model takes RGB images;" in err
    assert "unsupported encoding '32FC1'" in err
    not_a_model = tmp_path / "model.pt"
    not_a_model.write_bytes(b"junk")
    assert (
        run(
            [
                "bag-eval",
                str(write_bag(tmp_path / "bag", frames=1)),
                "--model",
                str(not_a_model),
                "--out",
                out,
            ]
        )
        == 2
    )
    assert f"{not_a_model}: not a TorchScript file" in capsys.readouterr().err


def test_an_image_topic_without_messages_is_an_error_naming_it(
    tmp_path: Path, tiny_model: Path, capsys
) -> None:
    bag = write_bag(tmp_path / "empty", frames=0)
    assert run(["bag-eval", str(bag), "--model", str(tiny_model), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert f"the image topic {IMAGE_TOPIC} has no messages" in err


@pytest.mark.parametrize("gap", ["nan", "-5", "0", "inf"])
def test_max_gap_must_be_finite_and_positive(tmp_path: Path, tiny_model: Path, gap: str) -> None:
    bag = write_bag(tmp_path / "bag", frames=2)
    with pytest.raises(SystemExit) as stop:
        main(["bag-eval", str(bag), "--model", str(tiny_model), "--max-gap-ms", gap])
    assert stop.value.code == 2


@pytest.mark.slow
def test_gating_reports_accuracy_before_and_after_the_nodes_gate(tmp_path):
    root = Path(__file__).resolve().parents[1]
    bag, model = root / "bags" / "demo", root / "models" / "demo.pt"
    args = ["bag-eval", str(bag), "--model", str(model), "--quiet", "--map", "none"]  # the jump checks
    assert main([*args, "--out", str(tmp_path / "off"), "--max-jump-m", "0", "--max-jump-deg", "0"]) == 0
    off = json.loads((tmp_path / "off" / "report.json").read_text())["meta"]["gating"]
    assert off["kept_share"] == 1.0
    assert off["kept"] == off["all"]
    tight = ["--max-jump-m", "0.05", "--max-speed-mps", "0.1", "--max-jump-deg", "0"]
    assert main([*args, "--out", str(tmp_path / "tight"), *tight]) == 0
    gating = json.loads((tmp_path / "tight" / "report.json").read_text())["meta"]["gating"]
    assert 0.0 < gating["kept_share"] < 1.0
    assert gating["settings"]["max_jump_m"] == 0.05
    assert gating["all"] == off["all"]
    assert gating["kept"]["frames"] == round(gating["kept_share"] * gating["all"]["frames"])


@pytest.mark.parametrize("value", ["-1", "nan", "inf", "far"])
def test_bad_gate_values_are_usage_errors(tmp_path, value, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["bag-eval", str(tmp_path), "--model", "m.pt", "--max-jump-m", value])
    assert exit_info.value.code == 2
    assert "--max-jump-m" in capsys.readouterr().err
