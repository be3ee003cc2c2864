"""`neuroloc bench model`: one run, one JSON with the sgemm peak and every form beside its backbone."""

import json

import pytest

from neuroloc_ros.cli import main
from neuroloc_ros.modelfile.build import export_untrained
from neuroloc_ros.modelfile.contract import ExportOptions
from neuroloc_ros.training.precision import cpu_has_bf16

pytestmark = pytest.mark.slow  # every exported form, ONNX and int8 included, timed

SMALL = ["--backbone", "resnet18", "--feat-dim", "32", "--size", "48", "--rounds", "2", "--no-hebbian"]


def test_one_json_has_the_peak_every_form_and_its_own_backbone(capsys, tmp_path):
    # The weights of an unfrozen model file (issue 17: `--checkpoint MODEL.pt`), that file timed too.
    model = export_untrained(
        tmp_path / "small.pt",
        backbone="resnet18",
        feat_dim=32,
        input_size=48,
        options=ExportOptions(frozen=False),
    )
    weights = ["--checkpoint", str(model), "--model", str(model)]
    assert main(["bench", "model", "--json", *SMALL, *weights]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["weights"] == str(model)
    assert result["input_size"] == 48
    assert result["sgemm"]["gflops_median"] > 1
    assert result["machine"]["cores"] >= 1
    assert "torch_capability" in result["machine"]
    shipped = next(iter(result["shipped"].values()))  # models/demo.pt through Localizer
    assert shipped["stored"] == "bf16"
    assert set(shipped["median_ms"]) == {"auto", "fp32", "bf16", "as-stored"}
    assert shipped["runs_in"]["auto"] == ("bf16" if result["machine"]["native_bf16"] else "fp32")
    assert min(result["gflop"].values()) > 0
    forms = ["fp32", "fp32_frozen", "bf16", "ort_fp32", "int8"] if cpu_has_bf16() else ["fp32", "fp32_frozen"]
    assert set(forms) <= set(result["models"])
    same_runtime = {"fp32": "fp32", "fp32_frozen": "fp32_frozen", "bf16": "bf16", "ort_fp32": "ort_fp32"}
    same_runtime |= {"int8": "ort_int8", "fp32_frozen_uncertainty": "fp32_frozen"}
    for name, row in result["models"].items():
        assert row["backbone"] == f"backbone_{same_runtime[name]}"
        backbone = result["backbones"][row["backbone"]]
        assert row["median"] > 0
        assert abs(row["ratio_to_backbone"] - row["median"] / backbone["median"]) < 1e-9
    frozen = result["models"]["fp32_frozen"]
    assert 0 < frozen["share_of_sgemm_peak_median"] == result["goals"]["fp32_frozen_share_of_sgemm_peak"]
    gaps = result["output_gap_to_fp32"]
    assert gaps["fp32_frozen"]["max_dt_m"] < 1e-4
    assert gaps["ort_fp32"]["max_dt_m"] < 1e-3
    assert result["hebbian"] is None
    cost = result["models"]["fp32_frozen_uncertainty"]["median"] / frozen["median"]
    assert abs(result["goals"]["uncertainty_cost"] - cost) < 1e-9

    own = result["shipped"][str(model)]  # auto against the fastest form of the same weights
    fastest = min(result["models"], key=lambda name: result["models"][name]["median"])
    assert own["fastest_export"] == fastest
    assert (
        abs(own["auto_vs_fastest_export"] - own["median_ms"]["auto"] / result["models"][fastest]["median"])
        < 1e-9
    )
    assert "auto_vs_fastest_export" not in shipped  # models/demo.pt: not the weights timed here
