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


def test_localizer_serves_single_frames_fused_where_faster(frozen: Path) -> None:
    lines: list[tuple[int, str]] = []
    localizer = Localizer(frozen, num_threads=1, log=lambda level, line: lines.append((level, line)))
    said = [line for level, line in lines if "fused oneDNN convolutions" in line and level == logging.INFO]
    assert len(said) == 1
    assert ("single frames run with" in said[0]) == localizer.fused_single_frames
    assert "ms per frame at load" in said[0]
    rgb = images(3)
    batch = localizer.predict(rgb)  # batches: the module itself
    for i in range(len(rgb)):
        one = localizer.predict(rgb[i])
        np.testing.assert_allclose(one.position[0], batch.position[i], atol=1e-5)
        np.testing.assert_allclose(one.orientation_wxyz[0], batch.orientation_wxyz[i], atol=1e-5)
        assert one.grid_index[0] == batch.grid_index[i]


def test_not_for_files_only_checked_bf16_or_a_learning_storage(frozen: Path, tmp_path: Path) -> None:
    assert not Localizer(frozen, num_threads=1, probe=False).fused_single_frames
    assert not Localizer(bundled("models/demo.pt"), num_threads=1, precision="as-stored").fused_single_frames
    learning = export_untrained(
        tmp_path / "online.pt",
        backbone="resnet18",
        feat_dim=32,
        input_size=64,
        options=ExportOptions(frozen=True, online_memory=True),
    )
    localizer = Localizer(learning, num_threads=1)
    localizer.set_online_memory(True)  # the fused copy's storage would not learn: it ends
    assert not localizer.fused_single_frames
    localizer.predict(images(1)[0])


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
