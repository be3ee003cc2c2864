"""Issue 17: precision and threads chosen for the CPU at load, bench JSONs that name their machine."""

from __future__ import annotations

import json
import logging
import zipfile
from pathlib import Path

import numpy as np
import pytest

from msg_adapters.pose import rotation_error_deg
from neuroloc_ros.bench.machine import bench_json
from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.modelfile import localizer as localizer_module
from neuroloc_ros.modelfile.cpu import CpuInfo, cpu_info, read_cpuinfo
from neuroloc_ros.modelfile.localizer import Localizer
from neuroloc_ros.modelfile.precision import PRECISION_CHOICES, probe_threads, thread_candidates
from neuroloc_ros.node.params import NodeSettings, parameter_specs
from neuroloc_ros.resources import bundled

DEMO = bundled("models/demo.pt")
AVX2 = CpuInfo("AMD EPYC", 2, "AVX2", frozenset({"avx", "avx2", "fma"}), "x86_64")
AMX = CpuInfo(
    "Intel Xeon Platinum 8480+", 2, "AVX512", frozenset({"avx2", "avx512f", "amx_bf16", "amx_int8"}), "x86_64"
)


@pytest.fixture
def lines() -> list[tuple[int, str]]:
    """What a Localizer said at load: (level, line)."""
    return []


def load(
    monkeypatch: pytest.MonkeyPatch, cpu: CpuInfo, lines: list[tuple[int, str]], **kwargs: object
) -> Localizer:
    """The demo model on `cpu` (the detection mocked), one thread unless asked otherwise."""
    monkeypatch.setattr(localizer_module, "cpu_info", lambda: cpu)
    kwargs.setdefault("num_threads", 1)
    return Localizer(DEMO, log=lambda level, line: lines.append((level, line)), **kwargs)  # type: ignore[arg-type]


def demo_frames(count: int) -> np.ndarray:
    """The demo bag's first images (640 x 480 RGB): the frames the demo model was trained for."""
    from neuroloc_ros import bags

    frames = []
    for _, msg in bags.iter_messages(bundled("bags/demo"), bags.IMAGE_TOPIC):
        frames.append(bags.rgb_of(msg))
        if len(frames) == count:
            break
    return np.stack(frames)


def test_cpuinfo_of_x86_and_arm() -> None:
    model, flags = read_cpuinfo("processor\t: 0\nmodel name\t: AMD EPYC 7B13\nflags\t\t: fpu avx2 fma\n\n")
    assert model == "AMD EPYC 7B13"
    assert "avx2" in flags
    _, arm = read_cpuinfo("processor\t: 0\nFeatures\t: fp asimd asimddp bf16 i8mm\n")
    arm_cpu = CpuInfo("Neoverse-V1", 4, "SVE256", arm, "aarch64")
    assert arm_cpu.native_bf16
    assert arm_cpu.native_int8
    assert not AVX2.native_bf16
    assert not AVX2.native_int8
    assert AMX.native_bf16
    assert AMX.native_int8
    here = cpu_info()
    assert here.cores >= 1
    assert here.capability
    assert here.model


def test_a_bf16_file_runs_in_fp32_without_native_bf16(monkeypatch, lines) -> None:
    rgb = demo_frames(4)
    fp32 = load(monkeypatch, AVX2, lines)
    assert (fp32.stored_precision, fp32.precision) == ("bf16", "fp32")
    assert fp32.module is not None
    assert fp32.module.code_with_constants[1].const_mapping  # frozen after the cast: weights are constants
    info = [line for level, line in lines if level == logging.INFO and "fused oneDNN" not in line]
    assert len(info) == 1
    assert "stored in bf16, runs in fp32" in info[0]
    assert "no native bf16" in info[0]
    lines.clear()
    bf16 = load(monkeypatch, AMX, lines)
    assert bf16.precision == "bf16"
    assert bf16.module is not None
    assert not bf16.module.code_with_constants[1].const_mapping  # as shipped: no cast, no freeze
    assert lines == []
    a, b = fp32.predict(rgb), bf16.predict(rgb)
    assert a.position.dtype == np.float64
    assert np.abs(a.position - b.position).max() < 0.01
    assert rotation_error_deg(a.orientation_wxyz, b.orientation_wxyz).max() < 0.2
    fp32.set_online_memory(True)  # the storage stays writable through the freeze
    fp32.predict(rgb[:1])
    fp32.set_online_memory(False)


def test_the_override(monkeypatch, lines) -> None:
    assert load(monkeypatch, AMX, lines, precision="fp32").precision == "fp32"
    assert "as asked" in lines[0][1]
    assert load(monkeypatch, AVX2, [], precision="as-stored").precision == "bf16"
    lines.clear()
    forced = load(monkeypatch, AVX2, lines, precision="bf16")
    assert forced.precision == "bf16"
    warnings = [line for level, line in lines if level == logging.WARNING]
    assert len(warnings) == 1
    assert "without native bf16" in warnings[0]
    assert "ms per 96x96 frame measured at load" in warnings[0]
    assert "x slower" in warnings[0]


def test_bad_precisions_are_refused_in_one_line(monkeypatch, tmp_path: Path) -> None:
    with pytest.raises(NeuroLocError, match="precision 'fp16' is not one of auto, fp32, bf16, as-stored"):
        load(monkeypatch, AVX2, [], precision="fp16")
    copy = tmp_path / "fp8.pt"
    with zipfile.ZipFile(DEMO) as src, zipfile.ZipFile(copy, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename.endswith("/extra/metadata.json"):
                data = json.dumps({**json.loads(data), "precision": "fp8"}).encode()
            dst.writestr(item, data)
    with pytest.raises(
        NeuroLocError, match=r"fp8.pt: metadata precision 'fp8' is not one of fp32, bf16, int8"
    ):
        Localizer(copy)
    with pytest.raises(ValueError, match="precision 'fp16' is not one of"):
        NodeSettings.from_values({s.name: s.default for s in parameter_specs()} | {"precision": "fp16"})
    assert PRECISION_CHOICES == ("auto", "fp32", "bf16", "as-stored")


def test_a_frozen_file_runs_only_in_its_own_precision(monkeypatch, tmp_path: Path) -> None:
    from neuroloc_ros.modelfile.build import export_untrained
    from neuroloc_ros.modelfile.contract import ExportOptions

    frozen = export_untrained(
        tmp_path / "f.pt", backbone="resnet18", feat_dim=32, input_size=48, options=ExportOptions(frozen=True)
    )
    monkeypatch.setattr(localizer_module, "cpu_info", lambda: AVX2)
    assert Localizer(frozen, num_threads=1).precision == "fp32"
    with pytest.raises(NeuroLocError, match="frozen TorchScript file in fp32, whose weights cannot be cast"):
        Localizer(frozen, num_threads=1, precision="bf16")


def test_threads_probed_at_load_and_too_many_warned(monkeypatch, lines) -> None:
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    probed = load(monkeypatch, AVX2, lines, num_threads=None)
    assert probed.num_threads in (1, 2)
    assert any("inference threads, the fewest within 10 %" in line for _, line in lines)
    lines.clear()
    assert load(monkeypatch, AVX2, lines, num_threads=3).num_threads == 3
    assert lines[0][0] == logging.WARNING
    assert "num_threads 3 is above the 2 cores" in lines[0][1]
    assert thread_candidates(1) == [1]
    assert thread_candidates(6) == [1, 2, 4, 6]
    slow = {1: 10.0, 2: 9.5}  # 2 threads only 5 % faster: 1 thread, a core left to the robot
    monkeypatch.setattr("neuroloc_ros.modelfile.precision.median_ms", lambda run: slow[_threads()])
    assert probe_threads(lambda: None, 2)[0] == 1
    slow[2] = 6.0
    assert probe_threads(lambda: None, 2)[0] == 2


def _threads() -> int:
    import torch

    return torch.get_num_threads()


def test_every_bench_json_names_its_machine() -> None:
    machine = json.loads(bench_json({"x": 1}))["machine"]
    assert machine["cores"] >= 1
    assert machine["model"]
    assert machine["torch_capability"]
    assert {"amx_bf16", "avx512_bf16", "avx512_vnni", "amx_int8"} <= set(machine["flags"])
    assert isinstance(machine["native_bf16"], bool)
    assert isinstance(machine["native_int8"], bool)
    benches = Path(__file__).resolve().parents[1] / "neuroloc_ros" / "bench"
    for path in benches.glob("*.py"):
        assert "json.dumps(result" not in path.read_text(), path.name  # every one prints bench_json
