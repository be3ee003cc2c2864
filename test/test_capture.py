"""`neuroloc capture` through the real CLI: synthetic scenes without poses, the llff sample, bad input."""

import contextlib
import io
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from msg_adapters.pose import quat_to_matrix
from neuroloc_ros.capture.frames import read_shots
from neuroloc_ros.capture.scale import align, rotation_errors_deg, umeyama
from neuroloc_ros.capture.sfm import image_pairs
from neuroloc_ros.cli import main
from neuroloc_ros.data import open_dataset
from neuroloc_ros.errors import NeuroLocError

pytestmark = pytest.mark.slow  # structure from motion (pycolmap)

pytest.importorskip("pycolmap")

FRAMES, SIZE = 40, (320, 240)
KNOWN = ["--camera-model", "PINHOLE", "--camera-params", "292.5,292.5,160.5,120.5"]
"""synth.json's K at 320 x 240 in COLMAP's pixel convention."""
FAST = ["--max-features", "1024", "--exhaustive-max", "0"]
"""1,024 SIFT features and sequential matching: a third of the defaults' time on these small images."""
SFM_UNITS = "scale unknown: poses in SfM units"


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rendered room with the grain of real surfaces, one loop of 40 frames at 320 x 240, also as a
    bag with its ground truth."""
    from neuroloc_ros.synth.generate import BagOptions, SynthConfig, generate
    from neuroloc_ros.synth.scene import SceneOptions

    out = tmp_path_factory.mktemp("capture") / "scene"
    config = SynthConfig(
        seed=6, frames=FRAMES, width=SIZE[0], height=SIZE[1], train_sequences=1, test_sequences=1,
        bag=BagOptions(sequences=(1,)), scene=SceneOptions(photo_texture=True),
    )  # fmt: skip
    generate(config, out, progress=False)
    return out


def capture(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, dict | str]:
    """Run `neuroloc capture ARGS --threads 1 --json`: (exit code, the summary or stderr)."""
    code = main(["capture", *args, "--threads", "1", "--json"])
    out, err = capsys.readouterr()
    return code, (json.loads(out) if code == 0 else err)


def by_name(frames: list, key=lambda f: f.image.name) -> dict:
    return {key(f): f for f in frames}


def all_frames(fmt: str, root: Path) -> list:
    return open_dataset(fmt, root, "train").frames + open_dataset(fmt, root, "test").frames


def seq_01(scene: Path) -> list:
    """The true frames of the scene's first sequence (its file names repeat in the second)."""
    return [f for f in all_frames("7scenes", scene) if f.image.parent.name == "seq-01"]


def compare(captured: list, truth: list, key=lambda f: f.image.name) -> dict[str, float]:
    """Sim(3) of captured centres onto the true ones: scale, RMSE share of the extent, rotation error."""
    est, ref = by_name(captured, key), by_name(truth, key)
    names = sorted(set(est) & set(ref))
    source = np.stack([est[n].position for n in names])
    target = np.stack([ref[n].position for n in names])
    scale, rotation, translation = umeyama(source, target)
    residuals = np.linalg.norm(scale * source @ rotation.T + translation - target, axis=1)
    estimated = np.stack([quat_to_matrix(est[n].orientation_wxyz) for n in names])
    reference = np.stack([quat_to_matrix(ref[n].orientation_wxyz) for n in names])
    # the frame's rotation from the rotations: centres on a flat loop leave its tilt to their noise
    u, _, vt = np.linalg.svd(np.einsum("nij,nkj->ik", reference, estimated))
    rotations = rotation_errors_deg(estimated, reference, u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt)
    extent = float(np.ptp(target, axis=0).max())
    return {
        "scale": scale,
        "rmse_share": float(np.sqrt(np.mean(residuals**2)) / extent),
        "rotation_deg": float(rotations.max()),
        "matched": len(names),
    }


@pytest.fixture(scope="module")
def folder_capture(scene: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("captured") / "room"
    code = main(["capture", str(scene / "seq-01"), str(out), *KNOWN, *FAST, "--threads", "1", "--json"])
    assert code == 0
    return out, json.loads((out / "capture.json").read_text())


def test_a_folder_registers_and_lands_near_the_true_poses(
    folder_capture: tuple[Path, dict], scene: Path
) -> None:
    out, record = folder_capture
    assert record["registered"] >= 0.95 * FRAMES  # issue 25's goals: >= 95 %, 1 % of the extent, 0.5 deg
    assert record["mean_reprojection_error_px"] < 0.5
    assert record["mean_track_length"] > 3.0
    truth = seq_01(scene)
    for fmt in ("colmap", "nerfstudio"):
        errors = compare(all_frames(fmt, out), truth)
        assert errors["matched"] == record["registered"]
        # the 600 training images of the demo room at 640 x 480: 0.02 %, 0.03 deg at worst (docs/datasets.md)
        assert errors["rmse_share"] < 0.01, (fmt, errors)
        assert errors["rotation_deg"] < 0.5, (fmt, errors)


def test_the_dataset_says_its_scale_is_unknown(folder_capture: tuple[Path, dict], capsys) -> None:
    out, record = folder_capture
    assert record["units"] == SFM_UNITS
    assert json.loads((out / "transforms.json").read_text())["neuroloc_units"] == SFM_UNITS
    for fmt in ("colmap", "nerfstudio"):
        assert main(["data", "info", fmt, str(out), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["units"] == SFM_UNITS
    assert not (out / "work").exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no staging folder left


def test_colmap_and_nerfstudio_readings_agree(folder_capture: tuple[Path, dict]) -> None:
    out, _ = folder_capture
    colmap = by_name(all_frames("colmap", out))
    nerfstudio = by_name(all_frames("nerfstudio", out))
    assert colmap.keys() == nerfstudio.keys()
    for name, frame in colmap.items():
        np.testing.assert_allclose(frame.position, nerfstudio[name].position, atol=1e-9)
        np.testing.assert_allclose(
            quat_to_matrix(frame.orientation_wxyz),
            quat_to_matrix(nerfstudio[name].orientation_wxyz),
            atol=1e-9,
        )
        assert frame.distortion == nerfstudio[name].distortion
        np.testing.assert_allclose(frame.intrinsics[:2, 2] + 0.5, nerfstudio[name].intrinsics[:2, 2])


def test_a_bag_with_ground_truth_gives_metric_poses(scene: Path, tmp_path: Path, capsys) -> None:
    bag = str(scene / "bags" / "seq-01")  # its CameraInfo gives the known K
    code, summary = capture(capsys, bag, str(tmp_path / "room"), *FAST)  # the default 2 % residual bound
    assert code == 0, summary
    assert isinstance(summary, dict)
    assert summary["units"].startswith("metres (Sim(3) to /ground_truth/pose")
    truth = open_dataset("bag", scene / "bags" / "seq-01", "train").frames  # message i is frame-i.png
    captured = by_name(all_frames("colmap", tmp_path / "room"))
    pairs = [
        (captured[f"frame-{i:06d}.png"], f) for i, f in enumerate(truth) if f"frame-{i:06d}.png" in captured
    ]
    assert len(pairs) >= 0.95 * FRAMES
    mine = np.stack([m.position for m, _ in pairs])
    true = np.stack([t.position for _, t in pairs])
    extent = float(np.ptp(true, axis=0).max())
    assert np.sqrt(np.mean(np.sum((mine - true) ** 2, axis=1))) < 0.01 * extent  # metric, in its frame
    assert umeyama(mine, true)[0] == pytest.approx(1.0, abs=0.02)  # the true scale within 2 %
    rotations = rotation_errors_deg(
        np.stack([quat_to_matrix(m.orientation_wxyz) for m, _ in pairs]),
        np.stack([quat_to_matrix(t.orientation_wxyz) for _, t in pairs]),
    )
    assert np.median(rotations) < 1.0  # the frame's tilt from the centres of a small, flat loop
    assert main(["data", "info", "colmap", str(tmp_path / "room"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["units"].startswith("metres")


def test_scale_from_a_measured_distance(
    folder_capture: tuple[Path, dict], scene: Path, tmp_path: Path, capsys
) -> None:
    truth = by_name(seq_01(scene))
    half = tmp_path / "half"  # the first half of the loop: its two ends are far apart
    half.mkdir()
    for name in sorted(f.image.name for f in all_frames("colmap", folder_capture[0]))[: FRAMES // 2]:
        shutil.copy(folder_capture[0] / "images" / name, half / name)
    a, b = sorted(p.name for p in half.iterdir())[:: FRAMES // 2 - 1]
    metres = float(np.linalg.norm(truth[a].position - truth[b].position))
    scale = ["--scale-from", a, b, f"{metres:.6f}"]
    code, summary = capture(capsys, str(half), str(tmp_path / "room"), *KNOWN, *FAST, *scale)
    assert code == 0, summary
    assert isinstance(summary, dict)
    assert summary["units"] == f"metres (--scale-from {a} {b} {metres:g} m)"
    errors = compare(all_frames("colmap", tmp_path / "room"), list(truth.values()))
    assert errors["scale"] == pytest.approx(1.0, abs=0.02)  # exact for the two; the rest as reconstructed


def refused(capsys, source: Path, out: Path, *extra: str) -> str:
    code, err = capture(capsys, str(source), str(out), *extra)
    assert code == 2
    assert isinstance(err, str)
    assert err.count("\n") == 1, err
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}")]
    return err


def write_images(folder: Path, images: list[np.ndarray]) -> Path:
    folder.mkdir(parents=True)
    for i, image in enumerate(images):
        cv2.imwrite(str(folder / f"img{i:03d}.png"), image)
    return folder


def test_too_few_images_are_refused(scene: Path, tmp_path: Path, capsys) -> None:
    two = tmp_path / "two"
    two.mkdir()
    for name in ("frame-000000.color.png", "frame-000005.color.png"):
        shutil.copy(scene / "seq-01" / name, two / name)
    err = refused(capsys, two, tmp_path / "out")
    assert "0 of 2 images registered" in err
    assert "needs 3 or more" in err


def test_identical_images_are_refused(scene: Path, tmp_path: Path, capsys) -> None:
    image = cv2.imread(str(scene / "seq-01" / "frame-000000.color.png"))
    err = refused(capsys, write_images(tmp_path / "same", [image] * 6), tmp_path / "out")
    assert "0 of 6 images registered: all 6 images are identical" in err


def test_textureless_images_are_refused(tmp_path: Path, capsys) -> None:
    images = [np.full((120, 160, 3), 40 + 20 * i, np.uint8) for i in range(6)]
    err = refused(capsys, write_images(tmp_path / "blank", images), tmp_path / "out")
    assert "0 of 6 images registered: too few features" in err


def test_images_without_overlap_are_refused(tmp_path: Path, capsys) -> None:
    rng = np.random.default_rng(0)
    images = [
        cv2.GaussianBlur(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8), (3, 3), 0) for _ in range(6)
    ]
    err = refused(capsys, write_images(tmp_path / "noise", images), tmp_path / "out")
    assert "0 of 6 images registered" in err


def test_an_existing_output_is_kept_without_overwrite(folder_capture: tuple[Path, dict], capsys) -> None:
    out, _ = folder_capture
    code, err = capture(capsys, str(out / "images"), str(out))
    assert code == 2
    assert "already exists (pass --overwrite" in str(err)
    assert (out / "capture.json").is_file()


def test_a_scale_source_that_disagrees_is_refused_with_the_residual() -> None:
    rng = np.random.default_rng(1)
    source = rng.normal(size=(30, 3))
    target = 2.0 * source + 1.0
    fit = align(source, target)
    assert fit.scale == pytest.approx(2.0)
    assert fit.rmse < 1e-9
    assert fit.inliers == 30
    target[3] += 50.0  # one outlier is dropped
    assert align(source, target).inliers == 29
    with pytest.raises(
        NeuroLocError, match=r"RMS residual of .* m over .* camera centres, .* extent \(bound 2\.00%\)"
    ):
        align(source, rng.permutation(target))


def test_pairs_are_exhaustive_for_few_images_and_sequential_with_anchors_for_many() -> None:
    names = [f"{i:03d}" for i in range(30)]
    assert len(image_pairs(names[:10], exhaustive_max=10, overlap=3, anchor_every=5)) == 45
    pairs = image_pairs(names, exhaustive_max=10, overlap=3, anchor_every=10)
    assert ("000", "001") in pairs
    assert ("000", "003") in pairs
    assert ("000", "004") not in pairs
    assert ("000", "020") in pairs
    assert ("010", "020") in pairs


def test_frames_from_a_video(scene: Path, tmp_path: Path) -> None:
    video = tmp_path / "walk.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, SIZE)
    for i in range(FRAMES):
        writer.write(cv2.imread(str(scene / "seq-01" / f"frame-{i:06d}.color.png")))
    writer.release()
    shots = read_shots(video, tmp_path / "images", every=3)
    assert [s.name for s in shots] == [f"frame-{i:06d}.png" for i in range(0, FRAMES, 3)]
    assert cv2.imread(str(tmp_path / "images" / shots[1].name)).shape == (SIZE[1], SIZE[0], 3)


def test_the_llff_sample_registers_and_matches_its_own_poses(
    sample_data: Path, tmp_path: Path, capsys
) -> None:
    horns = sample_data / "llff-horns"
    if not horns.is_dir():
        pytest.skip(f"real sample {horns} not found (see ../shared/data/README.md)")
    # 2,048 SIFT features and sequential matching (the photos' names are in capture order): half the
    # time of the defaults (8,192, exhaustive), which the synthetic folder above runs
    fast = ["--max-features", "2048", "--exhaustive-max", "0"]
    code, summary = capture(capsys, str(horns / "images"), str(tmp_path / "horns"), *fast)
    assert code == 0, summary
    assert isinstance(summary, dict)
    assert summary["registered"] >= 0.95 * 62
    errors = compare(all_frames("colmap", tmp_path / "horns"), all_frames("llff", horns))
    assert errors["rotation_deg"] < 1.0, errors


@pytest.fixture(scope="module")
def capture_maps(folder_capture: tuple[Path, dict], tiny_model: Path, tmp_path_factory) -> dict[str, tuple]:
    """`neuroloc map build colmap` of the captured room with SIFT, per --points: (SiteMap, stdout)."""
    from neuroloc_ros.modelfile.site_map import read_site_map

    out, folder = folder_capture[0], tmp_path_factory.mktemp("capture_maps")
    maps = {}
    for points in ("reconstruction", "auto"):
        command = ["map", "build", "colmap", str(out), "--model", str(tiny_model), "--feature", "sift"]
        command += ["--max-features", "300"]  # of 2,000 by default: these images have grain everywhere
        printed = io.StringIO()
        with contextlib.redirect_stdout(printed):
            code = main([*command, "--points", points, "--quiet", "-o", str(folder / f"{points}.map")])
        assert code == 0
        maps[points] = read_site_map(folder / f"{points}.map"), printed.getvalue()
    return maps


def test_a_map_from_the_reconstruction_keeps_its_bundle_adjusted_points(capture_maps, folder_capture) -> None:
    from neuroloc_ros.data.colmap import read_reconstruction

    site, _ = capture_maps["reconstruction"]
    assert site.build["feature_selection"]["points"] == "reconstruction"
    model = read_reconstruction(folder_capture[0] / "sparse" / "0")
    model_xyz = np.array([p.xyz for p in model.points3D.values()])
    xyz = site.arrays["point_xyz_P3"].astype(np.float64)
    assert 100 <= len(xyz) <= len(model_xyz)
    nearest = np.min(np.linalg.norm(xyz[:, None] - model_xyz[None], axis=2), axis=1)
    assert nearest.max() < 1e-5 * np.ptp(model_xyz, axis=0).max()  # its positions, as float32
    # each observation is a keyframe whose keypoint lies on the point's track: in front of it, in the image
    from neuroloc_ros.sitemap.geometry import camera_from_world, project

    a, camera = site.arrays, site.camera
    for point, keyframe in zip(a["observation_point_O"], a["observation_keyframe_O"], strict=True):
        pose = camera_from_world(a["keyframe_position_K3"][keyframe], a["keyframe_orientation_K4"][keyframe])
        (u, v), depth = (x[0] for x in project(xyz[point][None], *pose, camera.matrix()))
        assert depth > 0
        assert -0.5 <= u <= camera.width - 0.5
        assert -0.5 <= v <= camera.height - 0.5
    assert set(site.build["feature_selection"]["measured"]) == {"sift+reconstruction"}


def test_points_auto_measures_both_on_the_same_frames_and_keeps_the_better(capture_maps) -> None:
    site, printed = capture_maps["auto"]
    selection = site.build["feature_selection"]
    measured = selection["measured"]
    assert set(measured) == {"sift", "sift+reconstruction"}
    assert measured["sift"]["frames"] == measured["sift+reconstruction"]["frames"] > 0
    best = max(measured, key=lambda n: (measured[n]["refined"], -measured[n].get("median_position", 1e9)))
    assert selection["points"] == ("reconstruction" if best == "sift+reconstruction" else "triangulate")
    assert site.calibration["refined"] == measured[best]["refined"]  # the map is the one it chose
    assert site.calibration.get("median_position") == measured[best].get("median_position")
    assert site.keyframes == capture_maps["reconstruction"][0].keyframes  # the same keyframes either way
    assert "points auto: sift refined" in printed


def test_the_reconstructions_points_need_a_reconstruction(scene: Path, tiny_model: Path, tmp_path, capsys):
    command = ["map", "build", "7scenes", str(scene), "--model", str(tiny_model), "--quiet"]
    assert main([*command, "--points", "reconstruction", "-o", str(tmp_path / "m.map")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert "the 7scenes dataset has no reconstruction (--points reconstruction takes a colmap dataset)" in err
    assert not (tmp_path / "m.map").exists()


@pytest.mark.train
def test_a_model_trained_in_sfm_units_says_so_in_info_eval_and_the_node(folder_capture, tmp_path, capsys):
    from neuroloc_ros.node.serving import load_model, node_settings

    out = str(folder_capture[0])
    tiny = ["--backbone", "resnet18", "--feat-dim", "16", "--input-size", "32", "--batch-size", "8"]
    run = tmp_path / "run"
    train = ["train", "colmap", out, *tiny, "--epochs", "1", "--precision", "fp32"]
    assert main([*train, "--out", str(run), "--quiet"]) == 0
    assert main(["export", str(run / "last.pt"), "-o", str(tmp_path / "m.pt")]) == 0
    capsys.readouterr()
    assert main(["info", str(tmp_path / "m.pt")]) == 0
    assert json.loads(capsys.readouterr().out)["dataset"]["units"] == SFM_UNITS
    assert main(["eval", str(tmp_path / "m.pt"), "colmap", out, "--quiet", "--out", str(tmp_path / "e")]) == 0
    title, _, _, row, *_ = (tmp_path / "e" / "table.txt").read_text().splitlines()
    assert title.endswith(f"positions in its units, u ({SFM_UNITS}; the thresholds' cm and m read as u)")
    assert "u, " in row
    assert "m, " not in row
    said: list[str] = []
    load_model(node_settings(model_path=str(tmp_path / "m.pt")), lambda _level, line: said.append(line))
    assert f"m.pt: poses in its training set's units, not metres: {SFM_UNITS}" in "\n".join(said)
