"""Site maps in their own scale (issue 24), through the real CLI on rendered captures written as
nerfstudio folders: the same scene in metres x 1 and x 100 refines the same frames; a 48-frame
capture calibrates on folds when its tail is short; `--feature auto` keeps the feature its own
calibration frames measure best; a lens's distortion is undone before triangulation and PnP; a live
image at another resolution scales K; maps without a scale load with one line."""

import contextlib
import io
import json
import logging
import shutil
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from msg_adapters.camera import Distortion, PinholeCamera, undistort_points
from neuroloc_ros.cli import main
from neuroloc_ros.data import open_dataset
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.modelfile import site_map as contract
from neuroloc_ros.modelfile.site_map import read_site_map
from neuroloc_ros.sitemap.features import WORKING_LONG_SIDE, extract_features, make_extractor
from neuroloc_ros.sitemap.localize import Refiner
from neuroloc_ros.sitemap.scale import LEGACY
from neuroloc_ros.synth.generate import SynthConfig, generate

OPENGL = np.diag([1.0, -1.0, -1.0])
LENS = Distortion("opencv", (-0.25, 0.06, 0.0, 0.0))


def run(*args: object) -> str:
    """`neuroloc ARGS` as the console script runs it, in this process (no second torch start-up); its
    stdout. Anything but exit 0 fails with what it wrote to stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(arg) for arg in args])
    assert code == 0, err.getvalue()
    return out.getvalue()


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def write_capture(scene: Path, out: Path, *, scale: float = 1.0, lens: Distortion | None = None) -> Path:
    """Every frame of a rendered 7-Scenes folder as one nerfstudio capture, positions x `scale`;
    with `lens`, the images re-rendered through that lens and the lens declared."""
    frames = [f for split in ("train", "test") for f in open_dataset("7scenes", scene, split).frames]
    (out / "images").mkdir(parents=True)
    k = frames[0].intrinsics
    assert k is not None
    height, width = cv2.imread(str(frames[0].image)).shape[:2]
    camera = PinholeCamera.from_k(k.reshape(-1), width, height)
    if lens is not None:  # each pixel of the lens's image shows the pinhole image at its ideal position
        grid = np.stack(np.meshgrid(np.arange(width), np.arange(height)), axis=-1).reshape(-1, 2)
        ideal = undistort_points(grid.astype(np.float64), camera, lens).astype(np.float32)
        map_x, map_y = ideal[:, 0].reshape(height, width), ideal[:, 1].reshape(height, width)
    entries = []
    for n, frame in enumerate(frames):
        name = f"images/frame_{n:04d}.png"
        if lens is None:
            shutil.copy(frame.image, out / name)
        else:
            pinhole = cv2.imread(str(frame.image))
            cv2.imwrite(str(out / name), cv2.remap(pinhole, map_x, map_y, cv2.INTER_LINEAR))
        matrix = np.eye(4)
        matrix[:3, :3] = quat_to_matrix(frame.orientation_wxyz) @ OPENGL
        matrix[:3, 3] = frame.position * scale
        entries.append({"file_path": name, "transform_matrix": matrix.tolist()})
    content: dict[str, object] = {
        "fl_x": camera.fx,
        "fl_y": camera.fy,
        "cx": camera.cx,
        "cy": camera.cy,
        "w": width,
        "h": height,
        "frames": entries,
    }
    if lens is not None:
        content.update(
            camera_model="OPENCV", **dict(zip(("k1", "k2", "p1", "p2"), lens.coefficients, strict=True))
        )
    (out / "transforms.json").write_text(json.dumps(content))
    return out


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("scale") / "scene"
    generate(SynthConfig(seed=6, frames=24, width=320, height=240), out, progress=False)
    return out


@pytest.fixture(scope="module")
def two_scales(scene: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[float, dict[str, object]]:
    """The scene at x1 and x100: a model trained one epoch with the same seed, its map, its eval."""
    results: dict[float, dict[str, object]] = {}
    for scale in (1.0, 100.0):
        folder = tmp_path_factory.mktemp(f"x{scale:g}")
        capture = write_capture(scene, folder / "capture", scale=scale)
        train = ["--backbone", "resnet18", "--feat-dim", "32", "--input-size", "64", "--epochs", "1"]
        run(
            "train",
            "nerfstudio",
            capture,
            *train,
            "--batch-size",
            "16",
            "--seed",
            "0",
            "--out",
            folder / "run",
        )
        run("export", folder / "run" / "last.pt", "-o", folder / "model.pt")
        # x 100 builds with the feature x 1 chose (test_feature_auto holds auto's choice at x 1)
        same = ["--feature", results[1.0]["map"].feature] if results else []  # type: ignore[attr-defined]
        built = run("map", "build", "nerfstudio", capture, "--model", folder / "model.pt", "--quiet", *same)
        run(
            "eval",
            folder / "model.pt",
            "nerfstudio",
            capture,
            "--map",
            folder / "model.map",
            "--out",
            folder / "eval",
            "--quiet",
        )
        lines = (folder / "eval" / "per_frame.csv").read_text().splitlines()
        header = lines[0].split(",")
        rows = [dict(zip(header, line.split(","), strict=True)) for line in lines[1:]]
        results[scale] = {"map": read_site_map(folder / "model.map"), "rows": rows, "output": built}
    return results


@pytest.mark.train
def test_the_same_scene_in_two_scales_refines_the_same_frames(two_scales):
    small, large = two_scales[1.0], two_scales[100.0]
    refined = [[float(r["refined"]) for r in s["rows"]] for s in (small, large)]  # type: ignore[union-attr]
    assert refined[0] == refined[1]
    assert sum(refined[0]) >= 4
    for a, b in zip(small["rows"], large["rows"], strict=True):  # type: ignore[arg-type]
        if float(a["refined"]):
            assert float(b["translation_error_m"]) == pytest.approx(
                100 * float(a["translation_error_m"]), rel=0.05, abs=1e-3
            )
            assert float(b["confidence"]) == pytest.approx(float(a["confidence"]), abs=0.02)
    scales = [s["map"].scale for s in (small, large)]  # type: ignore[union-attr]
    for name in ("camera_extent", "spacing"):
        assert scales[1][name] == pytest.approx(100 * scales[0][name], rel=1e-6)
    for name in ("max_correction", "confidence_sigma"):  # NeuroLoc's errors: the same up to float rounding
        assert scales[1][name] == pytest.approx(100 * scales[0][name], rel=0.01)
    assert scales[1]["max_correction_deg"] == pytest.approx(scales[0]["max_correction_deg"], rel=0.01)


@pytest.mark.train
def test_a_short_capture_calibrates_on_folds_and_says_how_many(two_scales):
    site = two_scales[1.0]["map"]
    calibration = site.calibration  # type: ignore[union-attr]
    assert calibration["tail_frames"] < 10
    assert calibration["fold_frames"] > 0
    assert calibration["refined"] >= 10
    assert calibration["position_scale"] != 1.0
    output = two_scales[1.0]["output"]
    assert "uncalibrated" not in output
    assert f"calibrated on {calibration['refined']:.0f} refined of {calibration['frames']:.0f}" in output


@pytest.mark.train
def test_feature_auto_keeps_what_the_calibration_frames_measure_best(two_scales):
    site = two_scales[1.0]["map"]
    selection = site.build["feature_selection"]  # type: ignore[union-attr]
    measured = selection["measured"]
    assert set(measured) == {"orb", "sift"}
    assert site.feature == selection["chosen"]  # type: ignore[union-attr]
    best = max(measured, key=lambda n: (measured[n]["refined"], -measured[n].get("median_position", 1e9)))
    assert selection["chosen"] == best
    assert "feature auto: orb refined" in two_scales[1.0]["output"]


@pytest.mark.slow
def test_a_lens_is_undone_before_triangulation_and_pnp(scene, tiny_model, tmp_path):
    errors = {}
    for declared in (True, False):
        capture = write_capture(scene, tmp_path / f"declared_{declared}", lens=LENS)
        if not declared:
            content = json.loads((capture / "transforms.json").read_text())
            for key in ("camera_model", "k1", "k2", "p1", "p2"):
                del content[key]
            (capture / "transforms.json").write_text(json.dumps(content))
        out = tmp_path / f"{declared}.map"
        run(
            "map",
            "build",
            "nerfstudio",
            capture,
            "--model",
            tiny_model,
            "-o",
            out,
            "--quiet",
            "--feature",
            "orb",
        )
        site = read_site_map(out)
        assert site.distortion == (LENS if declared else Distortion())
        refiner = Refiner(site)
        test = open_dataset("nerfstudio", capture, "test")
        found = []
        for i in range(len(test)):
            frame = test.frames[i]
            result = refiner.refine(test.load_image(i), frame.position + 0.05, frame.orientation_wxyz)
            found.append(np.linalg.norm(result.position - frame.position) if result.refined else np.inf)
        errors[declared] = np.array(found)
    assert np.isfinite(errors[True]).sum() >= np.isfinite(errors[False]).sum()
    assert np.median(errors[True]) < 0.03
    assert np.median(errors[True]) < 0.6 * np.median(errors[False])


def test_a_live_image_at_another_resolution_scales_k(built, map_scene):
    refiner = Refiner(read_site_map(built[0]))
    test = open_dataset("7scenes", map_scene, "test")
    errors = {"full": [], "smaller": []}
    for i in range(0, len(test), 4):
        frame = test.frames[i]
        rgb = test.load_image(i)
        smaller = cv2.resize(
            rgb, (rgb.shape[1] * 3 // 4, rgb.shape[0] * 3 // 4), interpolation=cv2.INTER_AREA
        )
        for name, image in (("full", rgb), ("smaller", smaller)):
            result = refiner.refine(image, frame.position + 0.1, frame.orientation_wxyz)
            assert result.status != "wrong_size"
            if result.refined:
                errors[name].append(np.linalg.norm(result.position - frame.position))
    assert len(errors["smaller"]) >= 0.7 * len(errors["full"]) >= 3
    assert np.median(errors["smaller"]) < 2 * np.median(errors["full"]) + 0.02
    frame = test.frames[0]
    cropped = refiner.refine(test.load_image(0)[:, :200], frame.position, frame.orientation_wxyz)
    assert cropped.status == "wrong_size"


def test_features_of_a_large_image_come_at_the_working_resolution_in_its_pixels(scene):
    rgb = open_dataset("7scenes", scene, "train").load_image(0)
    large = cv2.resize(rgb, (rgb.shape[1] * 8, rgb.shape[0] * 8), interpolation=cv2.INTER_CUBIC)
    extractor = make_extractor("orb", 1000)
    found = extract_features(extractor, large)
    assert len(found) > 100
    assert found.keypoints_N2[:, 0].max() > WORKING_LONG_SIDE  # in the large image's pixels
    small = extract_features(extractor, cv2.resize(large, (WORKING_LONG_SIDE, WORKING_LONG_SIDE * 3 // 4)))
    assert abs(len(found) - len(small)) < 0.2 * len(small)


def rewrite_header(source: Path, out: Path, change) -> Path:
    with zipfile.ZipFile(source) as archive:
        header = json.loads(archive.read("header.json"))
        entries = {n: archive.read(n) for n in archive.namelist() if n != "header.json"}
    change(header)
    header["contents_sha256"] = contract._contents_sha256(header, entries)
    with zipfile.ZipFile(out, "w") as archive:
        archive.writestr("header.json", json.dumps(header))
        for name, data in entries.items():
            archive.writestr(name, data)
    return out


def test_a_map_without_a_scale_loads_with_todays_limits_and_one_line(built, tmp_path, caplog):
    old = rewrite_header(built[0], tmp_path / "old.map", lambda h: h.pop("scale"))
    site = read_site_map(old)
    assert site.scale == {}
    with caplog.at_level(logging.WARNING, logger="neuroloc_ros"):
        refiner = Refiner(site)
    assert refiner.scale == LEGACY
    assert (LEGACY.max_correction, LEGACY.max_correction_deg, LEGACY.confidence_sigma) == pytest.approx(
        (1.5, 30.0, 0.05)
    )
    lines = [r.getMessage() for r in caplog.records if "records no scale" in r.getMessage()]
    assert len(lines) == 1
    assert "rebuild it" in lines[0]


@pytest.mark.parametrize(
    ("change", "problem"),
    [
        (lambda h: h["scale"].update(spacing=-1.0), "scale spacing -1.0 is outside"),
        (lambda h: h["scale"].update(camera_extent=0.0), "scale camera_extent 0.0 is not > 0"),
        (lambda h: h["scale"].pop("neuroloc_p90"), "scale has no neuroloc_p90"),
        (lambda h: h["scale"].update(neuroloc_p90="far"), "scale neuroloc_p90 'far' is not a finite number"),
        (lambda h: h.update(scale=[1, 2]), "scale is not a mapping"),
        (
            lambda h: h.update(distortion={"model": "opencv", "coefficients": [float("nan"), 0, 0, 0]}),
            "not all finite",
        ),
        (
            lambda h: h.update(distortion={"model": "opencv", "coefficients": [-3.0, 0, 0, 0]}),
            "does not invert",
        ),
    ],
)
def test_a_forged_scale_or_lens_is_refused_in_one_line(built, tmp_path, change, problem):
    bad = rewrite_header(built[0], tmp_path / "forged.map", change)
    with pytest.raises(NeuroLocError, match=problem) as caught:
        read_site_map(bad)
    assert "\n" not in str(caught.value)


def zoomed(rgb: np.ndarray, factor: float) -> np.ndarray:
    """The image a camera with `factor` x the focal length takes from the same pose."""
    h, w = rgb.shape[:2]
    ch, cw = round(h / factor), round(w / factor)
    y0, x0 = (h - ch) // 2, (w - cw) // 2
    return cv2.resize(rgb[y0 : y0 + ch, x0 : x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)


def test_a_zoomed_camera_gets_no_confident_wrong_pose(built, map_scene):
    refiner = Refiner(read_site_map(built[0]))
    test = open_dataset("7scenes", map_scene, "test")
    outcomes = {1.0: [], 1.3: []}
    for factor, found in outcomes.items():
        for i in range(0, len(test), 2):
            frame = test.frames[i]
            result = refiner.refine(
                zoomed(test.load_image(i), factor), frame.position, frame.orientation_wxyz
            )
            error = np.linalg.norm(result.position - frame.position) if result.refined else np.nan
            found.append((result.status, error, result.confidence))
    right = [o for o in outcomes[1.0] if o[0] == "refined"]
    median = float(np.median([e for _, e, _ in right]))
    assert len(right) >= 0.6 * len(outcomes[1.0])
    zoomed_refined = [o for o in outcomes[1.3] if o[0] == "refined"]
    # The focal length is a nuisance in the covariance: a wrong one lowers the confidence.
    assert np.median([c for _, _, c in zoomed_refined]) < np.median([c for _, _, c in right])
    confident_wrong = [(e, c) for s, e, c in outcomes[1.3] if s == "refined" and c >= 0.5 and e > 10 * median]
    assert confident_wrong == []
