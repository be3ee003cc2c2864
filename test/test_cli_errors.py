"""Bad input to the `neuroloc` CLI: exit 2, one stderr line naming the problem.

No traceback and no warning (torch's included) may reach stderr before that line. The cases of
REAL_PROCESS, one per kind of command, run as real processes (what a start-up prints counts); the
others through `main` in this process, with stderr read at the file descriptor (what torch's C++
prints counts) and every Python warning recorded, not only the first of its kind.
"""

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from neuroloc_ros.cli import main

NEUROLOC = str(Path(sys.executable).parent / "neuroloc")
IMAGE_TOPIC = "/camera/image_raw"


class Pickled:
    """An arbitrary object: a checkpoint holding it must be refused, not unpickled."""


class RunsCode:
    """Unpickling this would create the file `marker`."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (Path.touch, (self.marker,))


@pytest.fixture(scope="module")
def bad(tmp_path_factory: pytest.TempPathFactory, damaged_models: dict[str, Path], tiny_model: Path) -> dict:
    """Named bad inputs (files, folders, bags); "tiny" and the damaged models from conftest too."""
    import torch

    from neuroloc_ros import bags
    from neuroloc_ros.modelfile.contract import METADATA_FILE, seal_metadata
    from neuroloc_ros.modelfile.reader import read_metadata

    folder = tmp_path_factory.mktemp("bad_inputs")
    files: dict = {"tiny": tiny_model, **damaged_models, "folder": folder / "a_folder"}
    files["folder"].mkdir()
    files["missing"] = folder / "missing.pt"
    files["empty"] = folder / "empty.pt"
    files["empty"].write_bytes(b"")
    files["text"] = folder / "text.pt"
    files["text"].write_text("hello, not a model\n")
    files["binary"] = folder / "binary.yaml"
    files["binary"].write_bytes(bytes(range(256)) * 4)
    files["raw_dict"] = folder / "raw_dict.pt"
    torch.save({"weights": torch.zeros(3), "epoch": 3}, files["raw_dict"])
    files["object"] = folder / "object.pt"
    torch.save({"model": Pickled()}, files["object"])
    files["marker"] = folder / "unpickled"
    files["runs_code"] = folder / "runs_code.pt"
    torch.save({"x": RunsCode(files["marker"])}, files["runs_code"])
    from neuroloc_ros.modelfile.build import export_untrained
    from neuroloc_ros.modelfile.contract import ExportOptions

    files["frozen"] = export_untrained(
        folder / "frozen.pt",
        backbone="resnet18",
        feat_dim=64,
        input_size=64,
        options=ExportOptions(frozen=True),
    )
    files["linear_weights"] = folder / "linear_weights.pth"
    torch.save(torch.nn.Linear(2, 2).state_dict(), files["linear_weights"])
    metadata = read_metadata(tiny_model)
    del metadata["grid"]
    files["no_grid"] = folder / "no_grid.pt"
    module = torch.jit.load(str(tiny_model))
    torch.jit.save(module, str(files["no_grid"]), _extra_files={METADATA_FILE: seal_metadata(metadata)})
    files["bag"] = folder / "two_images"
    files["no_images"] = folder / "no_images"
    for bag, frames in ((files["bag"], 2), (files["no_images"], 0)):
        with bags.BagWriter(bag, "mcap") as writer:
            writer.add_topic(IMAGE_TOPIC, bags.IMAGE)
            for k in range(frames):
                rgb = np.full((48, 64, 3), 40 * k, np.uint8)
                stamp = 1_700_000_000_000_000_000 + k * 100_000_000
                writer.write(IMAGE_TOPIC, stamp, bags.image_msg(rgb, stamp, "camera"))
    return files


SMALL_TRAIN = ("--backbone", "resnet18", "--feat-dim", "64", "--input-size", "32", "--epochs", "1")

# (command with {name} placeholders for `bad` entries and {scene}, {out}; what the line must say)
CASES = {
    "eval_no_input_size": (
        "eval {no_input_size} 7scenes {scene} --out {out} --quiet",
        "{no_input_size}: metadata input_size None is not an integer >= 32",
    ),
    "bag_eval_not_neuroloc": (
        "bag-eval {bag} --model {linear} --out {out} --quiet",
        "{linear}: not a NeuroLoc module",
    ),
    "bag_eval_gap_nan": (
        "bag-eval {bag} --model {tiny} --max-gap-ms nan --out {out}",
        "argument --max-gap-ms: 'nan' must be a finite number",
    ),
    "bag_eval_gap_negative": (
        "bag-eval {bag} --model {tiny} --max-gap-ms -5 --out {out}",
        "argument --max-gap-ms: '-5' must be a finite number > 0",
    ),
    "train_binary_config": (
        "train 7scenes {scene} --config {binary} --out {out} --quiet",
        "{binary}: not a text file",
    ),
    "export_raw_dict": ("export {raw_dict} -o {out}/x.pt", "{raw_dict}: not a NeuroLoc checkpoint"),
    "export_object": (
        "export {object} -o {out}/x.pt",
        "{object}: not a readable checkpoint (it holds a pickled ",
    ),
    "export_runs_code": (
        "export {runs_code} -o {out}/x.pt",
        "{runs_code}: not a readable checkpoint (it holds a pickled ",
    ),
    "export_frozen_torchscript": (  # an unfrozen model file exports (issue 17), a frozen one cannot
        "export {frozen} -o {out}/x.pt",
        "{frozen}: a frozen model file, whose weights are graph constants",
    ),
    "export_to_a_folder": (
        "export --untrained --backbone resnet18 --feat-dim 64 --input-size 32 -o {folder}",
        "{folder}: is a directory",
    ),
    "bag_eval_no_images": (
        "bag-eval {no_images} --model {tiny} --out {out} --quiet",
        f"{{no_images}}: the image topic {IMAGE_TOPIC} has no messages",
    ),
    "replay_no_images": (
        "replay {no_images} --model {tiny} --out {out} --quiet",
        f"{{no_images}}: the image topic {IMAGE_TOPIC} has no messages",
    ),
    "train_backbone_mismatch": (
        "train 7scenes {scene} --pretrained-backbone {linear_weights} --out {out} --quiet "
        + " ".join(SMALL_TRAIN),
        "{linear_weights}: not a matching ResNet state dict",
    ),
    "train_backbone_torchscript": (
        "train 7scenes {scene} --pretrained-backbone {tiny} --out {out} --quiet " + " ".join(SMALL_TRAIN),
        "{tiny}: not a readable torch state dict (it is an exported TorchScript model)",
    ),
    "eval_missing_model": ("eval {missing} 7scenes {scene} --out {out}", "{missing}: no such model file"),
    "eval_text_model": ("eval {text} 7scenes {scene} --out {out}", "{text}: not a TorchScript file"),
    "bag_eval_folder_model": (
        "bag-eval {bag} --model {folder} --out {out}",
        "{folder}: is a directory, not a model file",
    ),
    "bag_eval_empty_bag": (
        "bag-eval {empty} --model {tiny} --out {out}",
        "{empty}: not a readable ROS 2 bag",
    ),
    "replay_not_neuroloc": (
        "replay {bag} --model {linear} --out {out} --quiet",
        "{linear}: not a NeuroLoc module",
    ),
    "replay_no_grid": ("replay {bag} --model {no_grid} --out {out} --quiet", "{no_grid}: metadata grid spec"),
    "stability_empty_model": (
        "stability {empty} 7scenes {scene}",
        "{empty}: not a TorchScript file",
    ),
    "calibrate_text": (
        "calibrate {text} 7scenes {scene} -o {out}/c.pt --quiet",
        "{text}: not a readable checkpoint",
    ),
    "saliency_folder": (
        "saliency {folder} {text} -o {out}",
        "{folder}: is a directory, not a checkpoint file",
    ),
    "saliency_empty": ("saliency {empty} {text} -o {out}", "{empty}: not a readable checkpoint (empty"),
}


# A real process for each kind of command: a model file (eval), a checkpoint (export), training, a bag
# (bag-eval), the ROS tools (replay: in a process of its own, as it starts ROS).
REAL_PROCESS = frozenset(
    {"eval_text_model", "export_runs_code", "train_binary_config", "bag_eval_empty_bag"}
    | {name for name in CASES if name.startswith("replay_")}
)


def neuroloc(args: list[str], capfd: pytest.CaptureFixture[str], *, real_process: bool) -> tuple[int, str]:
    """Exit code and stderr of `neuroloc ARGS`; a Python warning a process would print fails the test."""
    if real_process:
        done = subprocess.run([NEUROLOC, *args], capture_output=True, text=True, timeout=120, check=False)
        return done.returncode, done.stderr
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for hidden in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
            warnings.simplefilter("ignore", hidden)  # what Python hides by default outside __main__
        try:
            code = main(args)
        except SystemExit as exc:  # argparse's errors, as the console script exits with them
            code = int(exc.code or 0)
    err = capfd.readouterr().err
    assert not caught, [str(w.message) for w in caught]
    return code, err


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_naming_it(
    case: str,
    bad: dict,
    synth_scene: Path,
    *,
    tmp_path: Path,
    ros_domain_module: int,
    capfd: pytest.CaptureFixture[str],
) -> None:
    command, expected = CASES[case]
    names = {**{k: str(v) for k, v in bad.items()}, "scene": str(synth_scene), "out": str(tmp_path / "out")}
    args = [part.format(**names) for part in command.split()]
    capfd.readouterr()  # what came before this case
    code, stderr = neuroloc(args, capfd, real_process=case in REAL_PROCESS)
    assert code == 2, stderr
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert expected.format(**names) in lines[0]
    assert "Traceback" not in stderr
    assert "Warning" not in stderr
    assert not bad["marker"].exists()  # no pickle was run
