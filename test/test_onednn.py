"""Issue 17: single frames through fused, prepacked oneDNN convolutions, where that is faster at load."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from neuroloc_ros.modelfile.build import export_untrained
from neuroloc_ros.modelfile.contract import ExportOptions
from neuroloc_ros.modelfile.localizer import Localizer
from neuroloc_ros.modelfile.onednn import FUSED_OPERATOR, fuse_convolutions
from neuroloc_ros.resources import bundled


@pytest.fixture(scope="module")
def frozen(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A frozen float32 export (resnet18, 64 px), as `neuroloc export` writes by default."""
    out = tmp_path_factory.mktemp("onednn") / "frozen.pt"
    return export_untrained(
        out, backbone="resnet18", feat_dim=32, input_size=64, options=ExportOptions(frozen=True)
    )


def images(count: int) -> np.ndarray:
    """Textured RGB frames of another size than the model's input (it resizes)."""
    return np.random.default_rng(3).integers(0, 256, (count, 120, 160, 3), np.uint8)


def test_the_fused_form_computes_what_the_module_does(frozen: Path) -> None:
    localizer = Localizer(frozen, num_threads=1, probe=False)
    assert localizer.module is not None
    fused = fuse_convolutions(localizer.module, localizer.input_size)
    assert fused is not None
    graph = str(fused.graph)
    assert "aten::conv2d" not in graph
    assert graph.count(FUSED_OPERATOR) == 20  # resnet18: 17 convolutions of 3x3 or 7x7, 3 downsampling
    assert graph.count('"add"') == 8  # every residual add (and its relu) inside a convolution
    rgb = torch.from_numpy(images(1))
    with torch.inference_mode():
        expected, got = localizer.module(rgb), fused(rgb)
    assert expected.keys() == got.keys()
    for name in expected:
        np.testing.assert_allclose(got[name].numpy(), expected[name].numpy(), rtol=1e-4, atol=1e-5)
    assert "aten::conv2d" in str(localizer.module.graph)  # the module itself is untouched


def loaded(path: Path, monkeypatch: pytest.MonkeyPatch, margin: float) -> tuple[Localizer, list[str]]:
    """`path` loaded with FUSED_MARGIN set to `margin` (-1: the fused form always counts as faster)."""
    from neuroloc_ros.modelfile import localizer as localizer_module

    monkeypatch.setattr(localizer_module, "FUSED_MARGIN", margin)
    lines: list[tuple[int, str]] = []
    localizer = Localizer(path, num_threads=1, log=lambda level, line: lines.append((level, line)))
    return localizer, [line for level, line in lines if "fused oneDNN" in line and level == logging.INFO]


def test_single_frames_run_fused_batches_unfused_with_the_same_poses(frozen: Path, monkeypatch) -> None:
    localizer, said = loaded(frozen, monkeypatch, -1.0)
    assert localizer.fused_single_frames
    assert len(said) == 1
    assert "single frames run with fused oneDNN convolutions" in said[0]
    assert "ms per frame at 1 threads" in said[0]
    rgb = images(3)
    batch = localizer.predict(rgb)  # batches: the module itself
    for i in range(len(rgb)):
        one = localizer.predict(rgb[i])  # the fused form
        np.testing.assert_allclose(one.position[0], batch.position[i], atol=1e-5)
        np.testing.assert_allclose(one.orientation_wxyz[0], batch.orientation_wxyz[i], atol=1e-5)
        assert one.grid_index[0] == batch.grid_index[i]


def test_a_fused_form_that_is_not_faster_is_dropped(frozen: Path, monkeypatch) -> None:
    localizer, said = loaded(frozen, monkeypatch, 1.0)  # it would have to take no time at all
    assert not localizer.fused_single_frames
    assert "single frames do not run with fused oneDNN convolutions" in said[0]


def test_not_for_files_only_checked_bf16_or_a_learning_storage(
    frozen: Path, tmp_path: Path, monkeypatch
) -> None:
    assert not Localizer(frozen, num_threads=1, probe=False).fused_single_frames
    assert not Localizer(bundled("models/demo.pt"), num_threads=1, precision="as-stored").fused_single_frames
    learning = export_untrained(
        tmp_path / "online.pt",
        backbone="resnet18",
        feat_dim=32,
        input_size=64,
        options=ExportOptions(frozen=True, online_memory=True),
    )
    localizer, _ = loaded(learning, monkeypatch, -1.0)
    assert localizer.fused_single_frames
    localizer.set_online_memory(True)  # the fused copy's storage would not learn: it ends
    assert not localizer.fused_single_frames
    before = localizer.predict(images(1)[0]).position
    assert not np.array_equal(before, localizer.predict(images(1)[0]).position)  # the storage learns


class Residual(torch.nn.Module):
    """One 3x3 convolution on a (1, 3, 16, 16) image, then what `forward` of a subclass does."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Conv2d(3, 3, 3, padding=1)


class AddRelu(Residual):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu_(self.conv(x) + x)


class AddWithAlpha(Residual):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu_(torch.add(self.conv(x), x, alpha=2))  # the fused add has no alpha


class AddScalar(Residual):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu_(self.conv(x) + 0.5)  # a scalar, not a tensor, to add


class UsedAgain(Residual):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c = self.conv(x)
        r = torch.relu_(c)
        return r + c  # the convolution's output is used again beside its relu: not fused with it


@pytest.mark.parametrize(
    ("net", "fused_adds"), [(AddRelu, 1), (AddWithAlpha, 0), (AddScalar, 0), (UsedAgain, 0)]
)
def test_only_what_the_fused_operator_computes_is_fused(net: type[Residual], fused_adds: int) -> None:
    module = torch.jit.freeze(torch.jit.script(net().eval()))
    fused = fuse_convolutions(module, 16)
    assert fused is not None
    assert "aten::conv2d" not in str(fused.graph)
    assert str(fused.graph).count('"add"') == fused_adds
    x = torch.randn(1, 3, 16, 16)
    with torch.inference_mode():
        torch.testing.assert_close(fused(x), module(x), rtol=1e-4, atol=1e-5)


def test_a_graph_without_convolutions_is_left_alone() -> None:
    linear = torch.jit.freeze(torch.jit.script(torch.nn.Sequential(torch.nn.Linear(4, 2)).eval()))
    assert fuse_convolutions(linear, 64) is None


def test_a_failing_fusion_leaves_the_model_serving(frozen: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from neuroloc_ros.modelfile import localizer as localizer_module

    def broken(module: torch.jit.ScriptModule, size: int) -> None:
        raise RuntimeError("unknown builtin op: mkldnn::_convolution_pointwise\nmore")

    monkeypatch.setattr(localizer_module, "fuse_convolutions", broken)
    lines: list[tuple[int, str]] = []
    localizer = Localizer(frozen, num_threads=1, log=lambda level, line: lines.append((level, line)))
    assert not localizer.fused_single_frames
    assert (
        logging.INFO,
        "frozen.pt: no fused oneDNN convolutions (unknown builtin op: mkldnn::_convolution_pointwise)",
    ) in lines
    assert np.isfinite(localizer.predict(images(1)[0]).position).all()
