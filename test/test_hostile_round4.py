"""Issue 26's hostile inputs (items 1, 2, 5 and 6), each through a real process and real files: forged
site maps through `neuroloc map info` and a real node (start-up and live swaps, whose memory is
released), hostile dataset files, and the smaller command-line cases. One line, never a traceback."""

import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
import zipfile
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from ros_probe import Probe, image_msg, serving, start_node

from neuroloc_ros.modelfile.site_map import MAP_FORMAT, _contents_sha256

BIN = Path(sys.executable).parent
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
RESTORE_SIGINT_AND_EXEC = (
    "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
    "os.execv(sys.argv[1], sys.argv[1:])"
)


def run(*args: str, program: str = "neuroloc", timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(BIN / program), *args], capture_output=True, text=True, timeout=timeout, check=False, env=ENV
    )


def one_line(done: subprocess.CompletedProcess, code: int, expected: str) -> str:
    """Exit `code` with exactly one stderr line, containing `expected`; the line."""
    assert done.returncode == code, (done.stdout, done.stderr)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, done.stderr
    assert expected in lines[0], lines[0]
    assert "Traceback" not in done.stderr + done.stdout
    return lines[0]


# --- forged site maps -----------------------------------------------------------------------------


def npy_header(shape: tuple[int, ...], descr: str = "<f4") -> bytes:
    """A version 1.0 .npy header declaring `shape` (whatever the data after it holds)."""
    text = repr({"descr": descr, "fortran_order": False, "shape": shape}).encode()
    text += b" " * (63 - (10 + len(text)) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text


def forge(
    src: Path,
    out: Path,
    *,
    header: Callable[[dict], None] | None = None,
    entries: Callable[[dict], None] | None = None,
    raw_header: str | None = None,
    extra_entries: int = 0,
) -> Path:
    """`src` written again with its header and entries changed and the contents sha256 recomputed
    (so that the reader's checks, not the hash, are what refuses it)."""
    with zipfile.ZipFile(src) as archive:
        head = json.loads(archive.read("header.json"))
        data = {name: archive.read(name) for name in archive.namelist() if name != "header.json"}
    if entries:
        entries(data)
    head["entry_bytes"] = {name: len(blob) for name, blob in data.items()}
    if header:
        header(head)
    head["contents_sha256"] = _contents_sha256(head, data)
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_STORED) as archive:
        archive.writestr("header.json", raw_header if raw_header is not None else json.dumps(head))
        for name, blob in data.items():
            archive.writestr(name, blob)
        for i in range(extra_entries):
            archive.writestr(f"x{i}", b"")
    return out


def _set(*keys: str, value: object) -> Callable[[dict], None]:
    def change(head: dict) -> None:
        target = head
        for key in keys[:-1]:
            target = target[key]
        target[keys[-1]] = value

    return change


def _huge_points(data: dict) -> None:
    data["point_xyz_P3.npy"] = npy_header((10**17, 3)) + bytes(4096)


def _huge_declared(head: dict) -> None:
    head["arrays"]["point_xyz_P3"][1] = [10**17, 3]


def _both_huge(head: dict) -> None:
    head["arrays"]["point_xyz_P3"][1] = [10**17, 3]


FORGED: dict[str, tuple[dict, str]] = {
    "nested_200000": ({"raw": "deep"}, "site map header is nested too deeply to read"),
    "nested_500": (
        {"header": _set("build", value=json.loads("[" * 500 + "]" * 500))},
        "nests deeper than 16",
    ),
    "feature_list": ({"header": _set("feature", value=["orb"])}, "site map feature list is not one of orb"),
    "feature_dict": ({"header": _set("feature", value={})}, "site map feature dict is not one of orb"),
    "calibration_10e400": (
        {"header": _set("calibration", "frames", value=10**400)},
        "site map calibration frames is not a finite number",
    ),
    "position_scale_1e-30": (
        {"header": _set("calibration", "position_scale", value=1e-30)},
        "calibration position_scale 1e-30 is outside 1e-06..1e+06",
    ),
    "camera_width_inf": ({"header": _set("camera", "width", value=float("inf"))}, "is not fx fy cx cy width"),
    "camera_fx_10e400": ({"header": _set("camera", "fx", value=10**400)}, "K is not 9 finite numbers"),
    "npy_shape_1e17": (
        {"entries": _huge_points},
        "array point_xyz_P3 is stored as float32 (100000000000000000, 3), its header declares",
    ),
    "npy_and_header_1e17": (
        {"entries": _huge_points, "header": _both_huge},
        "header declares array point_xyz_P3 as not float32",
    ),
    "zip_70000_entries": ({"extra_entries": 70_000}, "site map zip lists 70009 entries"),
    "zip_one_more_entry": ({"extra_entries": 1}, "site map zip lists 10 entries"),
}


@pytest.fixture(scope="module")
def forged(built: tuple[Path, str], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("forged")
    out = {}
    for name, (how, _) in FORGED.items():
        raw = None
        if how.get("raw") == "deep":
            raw = f'{{"format": "{MAP_FORMAT}", "build": {"[" * 200_000 + "]" * 200_000}}}'
        out[name] = forge(
            built[0],
            folder / f"{name}.map",
            header=how.get("header"),
            entries=how.get("entries"),
            raw_header=raw,
            extra_entries=how.get("extra_entries", 0),
        )
    return out


@pytest.mark.parametrize("case", sorted(FORGED))
def test_a_forged_map_is_one_line_from_map_info(forged: dict[str, Path], case: str):
    done = run("map", "info", str(forged[case]))
    one_line(done, 2, f"neuroloc: error: {forged[case]}: ")
    assert FORGED[case][1] in done.stderr, done.stderr


def test_the_written_map_still_reads_with_its_scale_and_distortion(built: tuple[Path, str]):
    done = run("map", "info", str(built[0]))
    assert done.returncode == 0, done.stderr
    info = json.loads(done.stdout)
    assert isinstance(info["scale"], dict)
    assert info["distortion"]["model"] == "none"


def test_a_forged_map_at_node_start_up_is_one_line_and_exit_1(
    ros_domain: int, tiny_model: Path, forged: dict[str, Path]
):
    cases = ("feature_list", "camera_width_inf")  # two processes at once: a TypeError and an overflow
    procs = [start_node("-p", f"model_path:={tiny_model}", "-p", f"map_path:={forged[c]}") for c in cases]
    for proc, case in zip(procs, cases, strict=True):
        proc.wait(120)
        output = proc.output()
        assert proc.returncode == 1, output
        lines = [line for line in output.splitlines() if line.strip()]
        assert len(lines) == 1, output
        assert FORGED[case][1] in lines[0]
        assert "Traceback" not in output


def vm(pid: int, field: str) -> int:
    """A /proc/PID/status memory field in kB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise AssertionError(f"no {field}")


@pytest.fixture(scope="module")
def node(ros_domain_module: int, tiny_model: Path, built: tuple[Path, str]) -> Iterator[Probe]:
    args = ["-p", f"model_path:={tiny_model}", "-p", f"map_path:={built[0]}", "-p", "image_qos:=reliable"]
    with serving(ros_domain_module, *args, "-p", "num_threads:=1") as probe:
        yield probe


def test_every_forged_map_as_a_live_swap_is_refused_and_the_old_map_serves(
    node: Probe, forged: dict[str, Path], built: tuple[Path, str], map_scene: Path
):
    from neuroloc_ros.data import open_dataset

    for case, path in forged.items():
        results = node.set(map_path=str(path))
        assert not results[0].successful, case
        assert path.name in results[0].reason, results[0].reason
        assert FORGED[case][1] in results[0].reason, results[0].reason
        assert "\n" not in results[0].reason
        assert node.proc.returncode is None, node.proc.output()
    assert node.get("map_path") == str(built[0])
    before = int(node.latest()["refined"]) + int(node.latest()["fallback"])
    node.gated_for(image_msg(open_dataset("7scenes", map_scene, "test").load_image(3)))  # ~/pose or rejected
    node.diag(lambda d: int(d["refined"]) + int(d["fallback"]) > before, "the old map still refining")
    assert "Traceback" not in node.proc.output()


def test_40_refused_map_swaps_release_their_memory(node: Probe, forged: dict[str, Path]):
    late = [forged["camera_width_inf"], forged["calibration_10e400"], forged["npy_shape_1e17"]]
    for path in late * 2:  # warm: the first refusals allocate what every later one reuses
        assert not node.set(map_path=str(path))[0].successful
    before = vm(node.proc.pid, "VmRSS")
    for i in range(40):
        assert not node.set(map_path=str(late[i % len(late)]))[0].successful
    after = vm(node.proc.pid, "VmRSS")
    print(f"RSS before {before / 1024:.1f} MB, after 40 refused map swaps {after / 1024:.1f} MB")
    assert after - before < 20 * 1024, (before, after)
    assert node.proc.returncode is None


def test_num_threads_beyond_64_is_refused_live(node: Probe):
    results = node.set(num_threads=200)
    assert not results[0].successful
    assert node.get("num_threads") == 1
    assert node.proc.returncode is None


def test_a_1x1_image_is_a_clean_fallback_not_a_failed_frame(node: Probe):
    before = node.latest()
    node.gated_for(image_msg(np.full((1, 1, 3), 128, np.uint8)))
    report = node.diag(
        lambda d: int(d["fallback"]) + int(d["rejected"]) > int(before["fallback"]) + int(before["rejected"]),
        "the 1 x 1 frame counted",
    )
    assert int(report["failed"]) == int(before["failed"]), report
    assert "inv_scale" not in node.proc.output()


# --- hostile dataset files ------------------------------------------------------------------------


def png_header_only(path: Path, width: int, height: int) -> None:
    """A PNG whose IHDR declares width x height, with one tiny IDAT: what a decoder would allocate for."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(bytes(1000)))
        + chunk(b"IEND", b"")
    )


@pytest.fixture
def scene_copy(synth_scene: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(synth_scene, tmp_path / "scene"))


def test_a_20000_by_20000_keyframe_png_is_refused_before_it_is_decoded(scene_copy: Path, tiny_model: Path):
    image = scene_copy / "seq-01" / "frame-000000.color.png"
    png_header_only(image, 20_000, 20_000)
    out = scene_copy.parent / "huge.map"
    done = run(
        "map", "build", "7scenes", str(scene_copy), "--model", str(tiny_model), "-o", str(out), "--quiet"
    )
    one_line(done, 2, f"{image}: image of 20000x20000 (400 megapixels) is larger than 100 megapixels")
    assert not out.exists()


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (
            '{"intrinsics": {"K": ' + "[" * 100_000 + "]" * 100_000 + "}}",
            "synth.json: nested too deeply to read",
        ),
        (
            '{"intrinsics": {"K": [[1' + "0" * 400 + ", 0, 1], [0, 1, 1], [0, 0, 1]]}}",
            "synth.json: no intrinsics K",
        ),
    ],
    ids=["nested", "k_10e400"],
)
def test_a_hostile_synth_json_is_one_line(scene_copy: Path, text: str, expected: str):
    (scene_copy / "synth.json").write_text(text)
    one_line(run("data", "info", "7scenes", str(scene_copy)), 2, expected)


# --- the smaller command-line cases ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["bench", "model", "--threads", "0"], "argument --threads: 0 is not in 1..64"),
        (["bench", "model", "--threads", "-1"], "argument --threads: -1 is not in 1..64"),
        (["synth", "OUT", "--size", "100000x100000"], "'100000x100000': width and height must be 16 to 8192"),
        (["synth", "OUT", "--fps", "nan"], "argument --fps: 'nan' must be a finite number"),
        (["synth", "OUT", "--fps", "0"], "argument --fps: '0' must be a number > 0 and at most 1000"),
    ],
    ids=["threads_0", "threads_-1", "synth_size", "synth_fps_nan", "synth_fps_0"],
)
def test_arguments_out_of_range_are_one_line(tmp_path: Path, args: list[str], expected: str):
    args = [str(tmp_path / "out") if a == "OUT" else a for a in args]
    one_line(run(*args), 2, expected)
    assert not (tmp_path / "out").exists()


def test_an_untrained_export_with_an_input_size_no_loader_takes_is_refused(tmp_path: Path):
    out = tmp_path / "x.pt"
    done = run(
        "export",
        "--untrained",
        "--backbone",
        "resnet18",
        "--feat-dim",
        "64",
        "--input-size",
        "100000",
        "-o",
        str(out),
    )
    one_line(done, 2, f"{out}: input size 100000 is outside 32..4096")
    assert not list(tmp_path.iterdir())


def test_an_untrained_export_applies_camera_from(tmp_path: Path, synth_scene: Path):
    out = tmp_path / "x.pt"
    args = ["export", "--untrained", "--backbone", "resnet18", "--feat-dim", "64", "--input-size", "32"]
    done = run(*args, "--camera-from", "7scenes", str(synth_scene), "-o", str(out))
    assert done.returncode == 0, done.stderr
    camera = json.loads(run("info", str(out)).stdout)["camera"]
    assert camera["width"] == 80
    assert camera["height"] == 60


def test_a_model_whose_metadata_says_fp32_over_bf16_weights_is_refused_at_load(
    tiny_model: Path, tmp_path: Path
):
    import torch

    from neuroloc_ros.errors import NeuroLocError
    from neuroloc_ros.modelfile.contract import METADATA_FILE, seal_metadata, weights_sha256
    from neuroloc_ros.modelfile.localizer import Localizer
    from neuroloc_ros.modelfile.reader import read_metadata

    module = torch.jit.load(str(tiny_model))
    module.net.to(dtype=torch.bfloat16)
    module.bf16 = True  # runs, in bf16
    metadata = read_metadata(tiny_model)
    assert metadata["precision"] == "fp32"
    metadata["weights_sha256"] = weights_sha256(module.net)
    out = tmp_path / "mislabelled.pt"
    torch.jit.save(module, str(out), _extra_files={METADATA_FILE: seal_metadata(metadata)})
    with pytest.raises(NeuroLocError, match=r"metadata precision fp32, but the weights are bfloat16"):
        Localizer(out, num_threads=1, probe=False)


def test_export_on_a_disk_without_room_refuses_before_writing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    from neuroloc_ros.errors import NeuroLocError
    from neuroloc_ros.modelfile import contract
    from neuroloc_ros.modelfile.build import export_untrained

    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(contract.shutil, "disk_usage", lambda _p: usage._replace(free=4 << 20))
    out = tmp_path / "x.pt"
    with pytest.raises(NeuroLocError, match=r"x.pt: not enough free space .* nothing written"):
        export_untrained(out, backbone="resnet18", feat_dim=64, input_size=32)
    assert not list(tmp_path.iterdir())


def test_a_full_disk_during_a_write_is_one_line_naming_the_file_and_leaves_nothing(tmp_path: Path):
    from neuroloc_ros.errors import NeuroLocError
    from neuroloc_ros.modelfile.contract import write_atomically

    def save(tmp: Path) -> None:
        tmp.write_bytes(b"half")
        raise OSError(28, "No space left on device")

    with pytest.raises(NeuroLocError, match=r"y.map: No space left on device; nothing written"):
        write_atomically(tmp_path / "y.map", save)
    assert not list(tmp_path.iterdir())


def test_sigint_while_the_commands_load_is_one_line_and_exit_130(tmp_path: Path):
    # A command that outlasts the signal on any machine (a 300-frame render): the SIGINT lands while
    # build_parser imports the command modules, or in the command; either way one line, exit 130.
    # A suite started in the background (`make test &`) inherits SIGINT ignored, which exec keeps: the
    # command starts from a shell that sets it back to the default, as a terminal's would have it.
    command = [str(BIN / "neuroloc"), "synth", str(tmp_path / "scene"), "--frames", "300"]
    proc = subprocess.Popen(
        [sys.executable, "-c", RESTORE_SIGINT_AND_EXEC, *command],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    time.sleep(0.8)  # after the interpreter started, while build_parser imports the command modules
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=180)  # a loaded machine takes seconds to leave the render
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    lines = [line for line in stderr.replace("\r", "\n").splitlines() if line.strip() and "%|" not in line]
    assert lines == ["neuroloc: interrupted"], stderr
