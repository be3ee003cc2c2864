"""The site map and the refinement: built by the real CLI on a rendered scene, checked against its
ground truth, bad maps refused in one line, degenerate scenes falling back without a NaN."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from msg_adapters.pose import quat_multiply, rotation_error_deg
from neuroloc_ros.data import open_dataset
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.modelfile.contract import file_sha256
from neuroloc_ros.modelfile.localizer import Localizer
from neuroloc_ros.modelfile.site_map import SiteMap, read_site_map, write_site_map
from neuroloc_ros.sitemap.localize import FALLBACKS, REFINED, Refiner
from neuroloc_ros.sitemap.pipeline import RefinedLocalizer, resolve_map_path
from neuroloc_ros.synth.generate import SynthConfig, generate
from neuroloc_ros.synth.scene import SceneOptions

NEUROLOC = [sys.executable, "-m", "neuroloc_ros.cli"]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*NEUROLOC, *map(str, args)], capture_output=True, text=True, timeout=600, check=False
    )


def perturbed(wxyz: np.ndarray, degrees: float, axis: tuple[float, float, float]) -> np.ndarray:
    half = np.radians(degrees) / 2
    turn = np.r_[np.cos(half), np.sin(half) * np.asarray(axis) / np.linalg.norm(axis)]
    return quat_multiply(turn, wxyz)


def test_map_build_prints_its_size_and_time_and_records_the_model(built, tiny_model):
    path, output = built
    assert "keyframes" in output
    assert "MB, built in" in output
    info = run("map", "info", path)
    assert info.returncode == 0, info.stderr
    header = json.loads(info.stdout)
    assert header["model_sha256"] == file_sha256(tiny_model)
    assert header["feature"] == "orb"
    assert header["points"] > 500
    assert header["keyframes"] >= 4
    started = time.monotonic()
    read_site_map(path)
    assert time.monotonic() - started < 2.0


def test_refinement_recovers_the_ground_truth_from_a_rough_prior(built, map_scene):
    refiner = Refiner(read_site_map(built[0]))
    test = open_dataset("7scenes", map_scene, "test")
    position_err, rotation_err, refined = [], [], 0
    for i in range(0, len(test), 4):
        frame = test.frames[i]
        prior_p = frame.position + np.array([0.2, -0.15, 0.1])
        prior_q = perturbed(frame.orientation_wxyz, 5.0, (0.3, 1.0, 0.2))
        result = refiner.refine(test.load_image(i), prior_p, prior_q)
        assert result.status in (REFINED, *FALLBACKS)
        if result.refined:
            refined += 1
            assert result.covariance_66 is not None
            assert np.all(np.isfinite(result.covariance_66))
            assert 0.0 < result.confidence < 1.0
            position_err.append(np.linalg.norm(result.position - frame.position))
            rotation_err.append(rotation_error_deg(frame.orientation_wxyz, result.orientation_wxyz))
    # The prior is 0.27 m and 5 deg off; this small, low-resolution scene (the demo's is measured by
    # `neuroloc bag-eval`) still brings the median far below both.
    assert refined >= 6
    assert np.median(position_err) < 0.1
    assert np.median(rotation_err) < 2.0


def test_a_prior_far_from_the_truth_falls_back_to_neurolocs_pose_flagged(built, map_scene, tiny_model):
    refined = RefinedLocalizer(Localizer(tiny_model), built[0])
    try:
        test = open_dataset("7scenes", map_scene, "test")
        rgb = test.load_image(0)
        refined.set_options(refined.options.__class__(max_correction_m=0.01, max_correction_deg=0.1))
        located = refined.locate(rgb)
    finally:
        refined.close()
    assert not located.refinement.refined
    assert located.refinement.status in FALLBACKS
    np.testing.assert_array_equal(located.published.position, located.neuroloc.position)
    assert located.published.confidence is not None
    assert located.published.confidence[0] == 0.0
    assert located.published.covariance is not None
    assert np.all(np.isfinite(located.published.covariance))


def test_eval_shows_refined_neuroloc_alone_and_retrieval(built, map_scene, tiny_model, tmp_path):
    result = run(
        "eval",
        tiny_model,
        "7scenes",
        map_scene,
        "--map",
        built[0],
        "--baselines",
        "--out",
        tmp_path,
        "--quiet",
    )
    assert result.returncode == 0, result.stderr
    report = json.loads((tmp_path / "report.json").read_text())
    assert list(report["methods"])[:2] == ["NeuroLoc (neuroloc) + site map", "NeuroLoc alone"]
    assert "retrieval" in report["methods"]
    refinement = report["meta"]["refinement"]
    assert refinement["frames"] == refinement["refined"] + refinement["fallback"] == 40
    header = (tmp_path / "per_frame.csv").read_text().splitlines()[0].split(",")
    assert {"refined", "inliers", "reprojection_px", "confidence", "sigma_position_m"} <= set(header)


def test_a_map_for_another_model_is_refused_naming_both(built, map_scene, tmp_path):
    from neuroloc_ros.modelfile.build import export_untrained

    other = export_untrained(tmp_path / "other.pt", backbone="resnet18", feat_dim=64, input_size=64, seed=1)
    with pytest.raises(NeuroLocError, match=r"site map built for the model with sha256 \w+, not .*other\.pt"):
        RefinedLocalizer(Localizer(other), built[0])
    result = run(
        "eval", other, "7scenes", map_scene, "--map", built[0], "--out", tmp_path / "eval", "--quiet"
    )
    assert result.returncode != 0
    assert len(result.stderr.strip().splitlines()) == 1
    assert "site map built for the model" in result.stderr


@pytest.mark.parametrize("damage", ["truncated", "flipped", "not_a_zip", "empty"])
def test_a_damaged_map_is_one_line(built, tmp_path, damage):
    data = built[0].read_bytes()
    bad = tmp_path / f"{damage}.map"
    if damage == "truncated":
        bad.write_bytes(data[: len(data) // 2])
    elif damage == "flipped":
        at = len(data) // 2
        bad.write_bytes(data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1 :])
    elif damage == "not_a_zip":
        bad.write_bytes(b"garbage" * 100)
    else:
        bad.write_bytes(b"")
    with pytest.raises(NeuroLocError) as caught:
        read_site_map(bad)
    message = str(caught.value)
    assert "\n" not in message
    assert str(bad) in message
    result = run("map", "info", bad)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1


def test_a_map_with_no_points_is_refused(built, tmp_path):
    site = read_site_map(built[0])
    empty = {**site.arrays}
    empty["point_xyz_P3"] = np.zeros((0, 3), np.float32)
    empty["point_descriptor_PD"] = np.zeros((0, site.arrays["point_descriptor_PD"].shape[1]), np.uint8)
    empty["observation_point_O"] = np.zeros(0, np.int32)
    empty["observation_keyframe_O"] = np.zeros(0, np.int32)
    with pytest.raises(NeuroLocError, match="no 3D points"):
        write_site_map(
            SiteMap(site.model_sha256, site.camera, site.feature, site.max_features, empty),
            tmp_path / "x.map",
        )


def test_points_on_one_line_fall_back_as_degenerate(built, map_scene):
    site = read_site_map(built[0])
    arrays = {**site.arrays}
    count = len(arrays["point_xyz_P3"])
    along = np.linspace(-1.0, 1.0, count, dtype=np.float32)
    arrays["point_xyz_P3"] = np.stack([along, along, np.full(count, 2.0, np.float32)], axis=1) + 2.0
    line = SiteMap(site.model_sha256, site.camera, site.feature, site.max_features, arrays)
    test = open_dataset("7scenes", map_scene, "test")
    result = Refiner(line).refine(
        test.load_image(0), test.frames[0].position, test.frames[0].orientation_wxyz
    )
    assert not result.refined
    assert result.status in FALLBACKS


@pytest.mark.parametrize("hard", ["textureless", "repeated_texture"])
def test_hard_scenes_never_give_a_nan_or_a_jump(hard, built, tmp_path, tiny_model):
    out = tmp_path / hard
    options = SceneOptions(**{hard: True})
    generate(SynthConfig(seed=4, frames=6, width=320, height=240, scene=options), out, progress=False)
    refiner = Refiner(read_site_map(built[0]))
    test = open_dataset("7scenes", out, "test")
    for i in range(len(test)):
        frame = test.frames[i]
        result = refiner.refine(test.load_image(i), frame.position, frame.orientation_wxyz)
        if result.refined:
            assert np.all(np.isfinite(result.position))
            assert np.linalg.norm(result.position - frame.position) <= refiner.options.max_correction_m
        else:
            assert result.position is None


def test_map_build_says_why_it_cannot(map_scene, tiny_model, tmp_path):
    one = tmp_path / "one"
    generate(SynthConfig(seed=4, frames=1, width=320, height=240, train_sequences=1), one, progress=False)
    result = run("map", "build", "7scenes", one, "--model", tiny_model, "-o", tmp_path / "x.map", "--quiet")
    assert result.returncode == 2
    assert "1 frame; a site map triangulates between two or more" in result.stderr
    assert not (tmp_path / "x.map").exists()


def test_map_path_resolution(tmp_path):
    model = tmp_path / "m.pt"
    assert resolve_map_path("auto", model) is None
    (tmp_path / "m.map").write_bytes(b"")
    assert resolve_map_path("auto", model) == tmp_path / "m.map"
    assert resolve_map_path("none", model) is None
    assert resolve_map_path("", model) is None
    assert resolve_map_path("/x/y.map", model) == Path("/x/y.map")


def test_the_seven_scenes_sample_builds_a_map_and_every_frame_falls_back(sample_data, tmp_path):
    stairs = sample_data / "7scenes-sample" / "stairs"
    model = Path(__file__).resolve().parents[1] / "models" / "demo.pt"
    out = tmp_path / "stairs.map"
    result = run("map", "build", "7scenes", stairs, "--model", model, "-o", out, "--quiet")
    assert result.returncode == 0, result.stderr
    site = read_site_map(out)
    assert site.points > 100  # back-projected from the real depth images
    result = run("eval", model, "7scenes", stairs, "--map", out, "--out", tmp_path / "eval", "--quiet")
    assert result.returncode == 0, result.stderr
    report = json.loads((tmp_path / "eval" / "report.json").read_text())
    refinement = report["meta"]["refinement"]
    assert refinement["frames"] == 6
    # Every frame is refined or a flagged fallback with NeuroLoc's pose (the demo model knows nothing
    # of the stairs, so today all six fall back); none is lost or half-refined.
    assert sum(refinement["by_status"].values()) == 6
    rows = (tmp_path / "eval" / "per_frame.csv").read_text().splitlines()
    header = rows[0].split(",")
    refined_col, error_col = header.index("refined"), header.index("translation_error_m")
    alone_col = header.index("NeuroLoc_alone_translation_error_m")
    for row in rows[1:]:
        values = row.split(",")
        if float(values[refined_col]) == 0.0:
            assert float(values[error_col]) == pytest.approx(float(values[alone_col]))


def forge(source: Path, out: Path, *, deflate: bool = False, **header_changes: object) -> Path:
    """`source` with header fields changed and the contents hash recomputed, as an attacker would."""
    import zipfile

    from neuroloc_ros.modelfile import site_map as contract

    with zipfile.ZipFile(source) as archive:
        header = json.loads(archive.read("header.json"))
        entries = {n: archive.read(n) for n in archive.namelist() if n != "header.json"}
    header.update(header_changes)
    header["contents_sha256"] = contract._contents_sha256(header, entries)
    compression = zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED
    with zipfile.ZipFile(out, "w", compression=compression) as archive:
        archive.writestr("header.json", json.dumps(header))
        for name, data in entries.items():
            archive.writestr(name, data)
    return out


@pytest.mark.parametrize(
    ("changes", "problem"),
    [
        ({"feature": "surf"}, "feature 'surf' is not one of orb, sift"),
        ({"max_features": "lots"}, "max_features 'lots' is not an integer"),
        ({"calibration": [1, 2]}, "calibration is not a mapping of finite numbers"),
        ({"calibration": {"position_scale": -1.0}}, "position_scale -1.0 is not > 0"),
        ({"camera": [585, 585]}, "camera or build is not a mapping"),
        ({"build": "abc"}, "camera or build is not a mapping"),
        ({"feature": "sift"}, "point_descriptor_PD has 32 along D, not 128"),
    ],
)
def test_a_forged_map_header_is_refused_in_one_line(built, tmp_path, changes, problem):
    bad = forge(built[0], tmp_path / "forged.map", **changes)
    with pytest.raises(NeuroLocError, match=problem):
        read_site_map(bad)


def test_a_map_with_compressed_entries_is_refused_without_inflating_them(built, tmp_path):
    bad = forge(built[0], tmp_path / "deflated.map", deflate=True)
    with pytest.raises(NeuroLocError, match="is compressed"):
        read_site_map(bad)


def test_keypoints_take_the_reconstructions_points_they_lie_on():
    import cv2

    from msg_adapters.camera import Distortion, PinholeCamera
    from neuroloc_ros.sitemap.features import LocalFeatures
    from neuroloc_ros.sitemap.reconstruction import Tracks, points_from_tracks

    def keypoints(*xy: tuple[float, float]) -> LocalFeatures:
        descriptors = np.arange(len(xy) * 4, dtype=np.uint8).reshape(-1, 4) * 10
        return LocalFeatures(np.array(xy, np.float32), descriptors)

    xyz = np.arange(15, dtype=np.float64).reshape(5, 3)
    # dataset frames 0, 1, 2; the keyframes are frames 2, 0, 1 in that order
    tracks = Tracks(
        xyz_P3=xyz,
        error_P=np.array([0.5, 0.5, 0.5, 0.5, 9.0]),  # point 4 reprojects badly in the reconstruction
        pixels=[
            np.array([[30.0, 30.0]]),
            np.zeros((0, 2)),
            np.array([[10.2, 10.0], [50.0, 51.4], [200.0, 200.0], [100.0, 100.0]]),
        ],
        point=[np.array([1]), np.zeros(0, np.int64), np.array([0, 1, 2, 4])],
    )
    first = keypoints((10.0, 10.0), (10.5, 10.0), (50.0, 50.0), (100.0, 100.0))
    second = keypoints((30.5, 30.0))
    points = points_from_tracks(
        [first, second, keypoints((5.0, 5.0))],
        np.array([2, 0, 1]),
        tracks,
        lens=(PinholeCamera(100.0, 100.0, 160.0, 120.0, 320, 240), Distortion()),
        norm=cv2.NORM_L2,
    )
    # observation 0 takes the nearer of two keypoints; points 2 and 3 have no keypoint on them, and
    # point 4 is not taken
    np.testing.assert_array_equal(points.xyz_P3, xyz[[0, 1]])
    observed = zip(points.observation_point_O.tolist(), points.observation_keyframe_O.tolist(), strict=True)
    assert sorted(observed) == [(0, 0), (1, 0), (1, 1)]
    np.testing.assert_array_equal(points.descriptors_PD[0], first.descriptors_ND[0])
    mean = (first.descriptors_ND[2].astype(float) + second.descriptors_ND[0]) / 2
    np.testing.assert_array_equal(points.descriptors_PD[1], np.rint(mean))


def test_a_calibration_map_triangulates_the_reconstructions_tracks_anew():
    import cv2

    from msg_adapters.camera import Distortion, PinholeCamera
    from neuroloc_ros.sitemap.features import LocalFeatures
    from neuroloc_ros.sitemap.geometry import camera_from_world, project
    from neuroloc_ros.sitemap.reconstruction import Tracks, points_from_tracks

    camera = PinholeCamera(200.0, 200.0, 160.0, 120.0, 320, 240)
    truth = np.array([[0.3, -0.2, 4.0], [-0.5, 0.4, 5.0]])
    positions = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
    orientations = np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])  # looking along +z
    k, views = camera.matrix(), zip(positions, orientations, strict=True)
    pixels = [project(truth, *camera_from_world(p, q), k)[0] for p, q in views]
    features = [LocalFeatures(px.astype(np.float32), np.full((2, 4), 7, np.uint8)) for px in pixels]
    adjusted = truth + 0.05  # what a bundle adjustment with other frames made of them
    tracks = Tracks(adjusted, np.zeros(2), pixels, [np.array([0, 1])] * 2)
    common = {"lens": (camera, Distortion()), "norm": cv2.NORM_L2}
    kept = points_from_tracks(features, np.array([0, 1]), tracks, **common)
    np.testing.assert_allclose(kept.xyz_P3, adjusted)
    anew = points_from_tracks(features, np.array([0, 1]), tracks, **common, poses=(positions, orientations))
    np.testing.assert_allclose(anew.xyz_P3, truth, atol=1e-3)
    # a track seen by one keyframe has nothing to triangulate from
    alone = points_from_tracks(
        features[:1], np.array([0]), tracks, **common, poses=(positions[:1], orientations[:1])
    )
    assert len(alone) == 0
