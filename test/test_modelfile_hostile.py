"""Forged and hostile model files (issue 19: items 1, 2, the model-file half of 8), each refused in one line.

Real files, the real CLI in a subprocess where it is cheap: forged modules with copied metadata,
metadata that asks for absurd sizes, deflated entries that would inflate to gigabytes, paths that
are not regular files, and the mode files are written with.
"""

import json
import os
import stat
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from neuroloc_ros.checkpoint import Checkpoint, PoseStats, save_checkpoint
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.modelfile.build import export_untrained, untrained_grid
from neuroloc_ros.modelfile.contract import METADATA_FILE, ExportOptions, seal_metadata, weights_sha256
from neuroloc_ros.modelfile.localizer import Localizer, NonFiniteOutputError
from neuroloc_ros.modelfile.reader import read_metadata
from neuroloc_ros.modelfile.torchscript import frozen_weights_sha256

ROOT = Path(__file__).resolve().parents[1]


def neuroloc(*args: str) -> subprocess.CompletedProcess:
    """The real CLI in a child process; its peak RSS is in the returned object's `maxrss_mb`."""
    script = (
        "import resource, sys\nfrom neuroloc_ros.cli import main\ncode = main(sys.argv[1:])\n"
        "peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "sys.stderr.write(f'\\nMAXRSS {peak}\\n')\nsys.exit(code)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script, *args], capture_output=True, text=True, timeout=120, check=False
    )
    lines = done.stderr.strip().splitlines()
    done.maxrss_mb = int(lines[-1].split()[1]) / 1024 if lines and lines[-1].startswith("MAXRSS") else 0.0
    done.stderr = "\n".join(lines[:-1]).strip()
    return done


class _Plausible(nn.Module):
    """Returns a pose dict of the right names; `good` shapes, or one wrong; zero quaternions if asked."""

    def __init__(self, shapes_ok: bool, zero: bool) -> None:
        super().__init__()
        self.net = nn.Linear(3, 3)
        self.shapes_ok = shapes_ok
        self.zero = zero

    def forward(self, rgb: Tensor) -> dict[str, Tensor]:
        batch = rgb.shape[0]
        quat = torch.zeros(batch, 4, dtype=torch.float64)
        if not self.zero:
            quat[:, 0] = 1.0
        position = torch.zeros(batch, 3 if self.shapes_ok else 2, dtype=torch.float64)
        return {
            "position": position,
            "orientation_wxyz": quat,
            "grid_center": torch.zeros(batch, 3, dtype=torch.float64),
            "grid_index": torch.zeros(batch, dtype=torch.int64),
        }


def _save(module: torch.jit.ScriptModule, metadata: dict, out: Path, *, seal: bool = True) -> Path:
    text = seal_metadata(metadata) if seal else json.dumps(metadata)
    torch.jit.save(module, str(out), _extra_files={METADATA_FILE: text})
    return out


@pytest.fixture(scope="module")
def forged(tiny_model: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("forged")
    base = read_metadata(tiny_model)
    files = {}
    linear = torch.jit.script(nn.Linear(3, 3))
    files["frozen_no_sha"] = _save(
        linear, {k: v for k, v in base.items() if k != "weights_sha256"} | {"frozen": True}, folder / "a.pt"
    )
    files["frozen_linear"] = _save(
        linear, base | {"frozen": True, "weights_sha256": frozen_weights_sha256(linear)}, folder / "b.pt"
    )
    for name, shapes_ok, zero in (("wrong_shape", False, False), ("zero_quat", True, True)):
        module = torch.jit.script(_Plausible(shapes_ok, zero))
        meta = base | {"frozen": False, "weights_sha256": weights_sha256(module.net)}
        files[name] = _save(module, meta, folder / f"{name}.pt")
    module = torch.jit.load(str(tiny_model))
    files["huge_input"] = _save(module, base | {"input_size": 12000}, folder / "huge_input.pt")
    files["edited"] = _save(module, base | {"input_size": 48}, folder / "edited.pt", seal=False)
    files["long_list"] = _save(module, base | {"dataset": {"x": list(range(5000))}}, folder / "long_list.pt")
    return files


@pytest.mark.parametrize(
    ("name", "problem"),
    [
        ("frozen_no_sha", "not a NeuroLoc model (its metadata has no weights_sha256)"),
        ("frozen_linear", "not a NeuroLoc module (its test call failed"),
        ("wrong_shape", "not a NeuroLoc model (output position has shape (1, 2), not (1, 3))"),
        ("huge_input", "metadata input_size 12000 is not an integer >= 32 and <= 4096"),
        ("edited", "the metadata does not match its metadata_sha256"),
        ("long_list", "metadata.dataset.x has 5000 items (at most 4096)"),
    ],
)
def test_a_forged_file_is_refused_at_load_in_one_line(forged, name, problem):
    with pytest.raises(NeuroLocError) as caught:
        Localizer(forged[name])
    assert problem in str(caught.value)
    assert len(str(caught.value).splitlines()) == 1


def test_a_model_returning_zero_quaternions_loads_but_each_prediction_is_refused(forged):
    localizer = Localizer(forged["zero_quat"])
    with pytest.raises(NonFiniteOutputError, match="zero-norm quaternion for image 0 of the batch"):
        localizer.predict(np.zeros((40, 50, 3), np.uint8))


def test_the_interface_is_what_the_module_has_not_what_the_metadata_says(forged, tiny_model):
    # zero_quat's metadata promises online_memory (copied from an unfrozen file); it has no method
    localizer = Localizer(forged["zero_quat"])
    assert read_metadata(forged["zero_quat"])["online_memory"] is True
    assert not localizer.writable_storage
    with pytest.raises(NeuroLocError, match="storage is fixed"):
        localizer.set_online_memory(True)
    assert Localizer(tiny_model).writable_storage


def test_new_files_seal_their_metadata_and_the_older_format_still_loads(tiny_model):
    metadata = read_metadata(tiny_model)
    assert len(metadata["metadata_sha256"]) == 64
    demo = ROOT / "models" / "demo.pt"
    assert "metadata_sha256" not in read_metadata(demo)  # written before the field existed
    assert Localizer(demo).predict(np.zeros((60, 80, 3), np.uint8)).position.shape == (1, 3)


def _rewrite(source: Path, out: Path, name: str, *, head: bytes, filler: int, tail: bytes) -> Path:
    """`source`'s archive with entry `name` (replaced or added) deflated: head, `filler` spaces, tail."""
    with zipfile.ZipFile(source) as src, zipfile.ZipFile(out, "w") as dst:
        prefix = src.namelist()[0].split("/")[0]
        for info in src.infolist():
            if info.filename != f"{prefix}/{name}":
                dst.writestr(info, src.read(info))
        info = zipfile.ZipInfo(f"{prefix}/{name}")
        info.compress_type = zipfile.ZIP_DEFLATED
        with dst.open(info, "w", force_zip64=True) as handle:
            handle.write(head)
            chunk = b" " * (1 << 20)
            for _ in range(filler >> 20):
                handle.write(chunk)
            handle.write(tail)
    return out


@pytest.fixture(scope="module")
def bombs(tiny_model: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("bombs")
    text = seal_metadata(read_metadata(tiny_model)).encode()
    size = 300 << 20  # valid JSON of 300 MB (and a data record of 300 MB), deflated to < 1 MB each
    return {
        "metadata": _rewrite(
            tiny_model,
            folder / "metadata.pt",
            f"extra/{METADATA_FILE}",
            head=text[:-1],
            filler=size,
            tail=b"}",
        ),
        "record": _rewrite(tiny_model, folder / "record.pt", "data/999", head=b"", filler=size, tail=b""),
    }


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "problem"),
    [("metadata", "metadata.json would inflate to 3145"), ("record", "data/999 would inflate to 3145")],
)
def test_an_entry_that_would_inflate_is_refused_from_the_zip_header(
    bombs, tiny_model, synth_scene, name, problem
):
    assert bombs[name].stat().st_size < tiny_model.stat().st_size + (5 << 20)
    baseline = neuroloc("info", str(tiny_model))
    assert baseline.returncode == 0
    for command in (("info", str(bombs[name])), ("eval", str(bombs[name]), "7scenes", str(synth_scene))):
        done = neuroloc(*command)
        assert done.returncode == 2, done.stderr
        assert len(done.stderr.splitlines()) == 1, done.stderr
        assert problem in done.stderr
        assert "Traceback" not in done.stderr
        if command[0] == "info":  # not the 300 MB the entry would inflate to
            assert done.maxrss_mb < baseline.maxrss_mb + 50, (
                f"{done.maxrss_mb:.0f} / {baseline.maxrss_mb:.0f} MB"
            )


def test_paths_that_are_not_regular_files_are_named_so(tmp_path):
    link = tmp_path / "zero.pt"
    link.symlink_to("/dev/zero")
    fifo = tmp_path / "fifo.pt"
    os.mkfifo(fifo)
    for path in (link, fifo):
        done = neuroloc("info", str(path))
        assert done.returncode == 2
        assert (
            done.stderr
            == f"neuroloc: {path}: not a regular file (a device, FIFO or socket), not a model file"
            or ("not a regular file" in done.stderr and len(done.stderr.splitlines()) == 1)
        ), done.stderr
    done = neuroloc("info", str(tmp_path / "missing.pt"))
    assert "no such model file" in done.stderr


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_files_are_written_with_the_umask_mode(tmp_path, umask):
    old = os.umask(umask)
    try:
        model = export_untrained(
            tmp_path / "m.pt", backbone="resnet18", feat_dim=16, input_size=32, options=ExportOptions()
        )
        ckpt = tmp_path / "c.pt"
        state = {"w": torch.zeros(2)}
        save_checkpoint(ckpt, Checkpoint({}, state, PoseStats(), untrained_grid().to_dict()))
    finally:
        os.umask(old)
    for path in (model, ckpt):
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask, path


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_a_live_swap_to_a_forged_file_is_refused_and_20_refusals_leave_no_memory_behind(
    ros_domain, forged, tiny_model
):
    from ros_probe import image_msg, scene, serving

    with serving(ros_domain, "-p", f"model_path:={tiny_model}", "-p", "image_qos:=reliable") as probe:
        probe.pose_for(image_msg(scene(1)))
        for name in ("frozen_no_sha", "frozen_linear", "wrong_shape", "huge_input", "edited"):
            result = probe.set(model_path=str(forged[name]))[0]
            assert not result.successful, name
            assert "model not swapped" in result.reason
        probe.pose_for(image_msg(scene(2)))  # still serving the old model
        before = _rss_mb(probe.proc.pid)
        for i in range(20):
            assert not probe.set(model_path=str(forged[("frozen_linear", "wrong_shape")[i % 2]]))[
                0
            ].successful
        probe.pose_for(image_msg(scene(3)))
        growth = _rss_mb(probe.proc.pid) - before
        assert probe.proc.returncode is None
    assert growth < 20.0, f"RSS grew {growth:.1f} MB over 20 refused swaps"
