import hashlib

import numpy as np
import pytest
import torch

from neuroloc_ros.errors import NeuroLocError
from neuroloc_ros.modelfile.localizer import Localizer


@pytest.fixture(scope="module")
def localizer(tiny_model):
    return Localizer(tiny_model, num_threads=1)


def rgb(*shape: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def test_single_image_and_batch_both_come_back_batched(localizer):
    single = localizer.predict(rgb(70, 90, 3))
    assert single.position.shape == (1, 3)
    assert single.position.dtype == np.float64
    assert single.orientation_wxyz.shape == (1, 4)
    assert single.grid_center.shape == (1, 3)
    assert single.grid_index.shape == (1,)
    assert single.grid_index.dtype == np.int64
    batch = localizer.predict(np.stack([rgb(70, 90, 3), rgb(70, 90, 3, seed=1)]))
    assert batch.position.shape == (2, 3)
    np.testing.assert_allclose(batch.position[:1], single.position, atol=1e-5)
    assert (batch.orientation_wxyz[:, 0] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(batch.orientation_wxyz, axis=1), 1.0, atol=1e-6)


def test_attributes(localizer, tiny_model):
    assert localizer.input_size == 64
    assert localizer.metadata["variant"] == "neuroloc"
    assert localizer.sha256 == hashlib.sha256(tiny_model.read_bytes()).hexdigest()


def test_online_memory_makes_predictions_depend_on_history(tiny_model):
    loc = Localizer(tiny_model)
    image = rgb(64, 64, 3)
    frozen = [loc.predict(image).position for _ in range(2)]
    np.testing.assert_array_equal(frozen[0], frozen[1])
    loc.set_online_memory(True)
    loc.predict(rgb(64, 64, 3, seed=5))
    changed = loc.predict(image).position
    assert not np.array_equal(changed, frozen[0])
    loc.set_online_memory(False)
    np.testing.assert_array_equal(loc.predict(image).position, loc.predict(image).position)


@pytest.mark.parametrize(
    ("value", "match"),
    [
        (np.zeros((64, 64, 3), dtype=np.float32), "uint8"),
        (np.zeros((64, 64, 4), dtype=np.uint8), "RGB of shape"),
        (np.zeros((64, 64), dtype=np.uint8), "RGB of shape"),
        (np.zeros((0, 64, 64, 3), dtype=np.uint8), "empty"),
        ([[1, 2, 3]], "numpy array"),
    ],
)
def test_inputs_it_cannot_serve(localizer, value, match):
    with pytest.raises(NeuroLocError, match=match):
        localizer.predict(value)


def test_bad_model_files_name_the_file_and_problem(tmp_path, tiny_model):
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(tiny_model.read_bytes()[:100_000])
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x13garbage" * 50)
    foreign = tmp_path / "foreign.pt"
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), str(foreign))
    cases = [
        (tmp_path / "missing.pt", "no such model file"),
        (truncated, "not a TorchScript file"),
        (corrupt, "not a TorchScript file"),
        (foreign, "not a NeuroLoc model"),
    ]
    for path, problem in cases:
        with pytest.raises(NeuroLocError) as info:
            Localizer(path)
        assert str(info.value).startswith(f"{path}: {problem}"), str(info.value)


def test_weights_that_do_not_match_their_sha256_are_refused_in_one_line(damaged_models):
    with pytest.raises(NeuroLocError, match=r"flipped\.pt: the weights do not match the sha256"):
        Localizer(damaged_models["flipped"])


def test_a_nan_pose_is_never_returned_and_eval_names_the_frame(damaged_models, tmp_path, synth_scene, capsys):
    from neuroloc_ros.cli import main
    from neuroloc_ros.modelfile.localizer import NonFiniteOutputError

    nan_model = damaged_models["nan"]
    with pytest.raises(NonFiniteOutputError, match="non-finite pose for image 0") as caught:
        Localizer(nan_model).predict(rgb(2, 40, 50, 3))
    assert caught.value.frames == [0, 1]
    capsys.readouterr()  # what loading it said went wherever an earlier command in this process left it
    assert (
        main(["eval", str(nan_model), "7scenes", str(synth_scene), "--quiet", "--out", str(tmp_path / "e")])
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "non-finite pose for frame" in err
    assert "frame-000000.color.png" in err
    assert not (tmp_path / "e" / "report.json").exists()


@pytest.mark.parametrize(
    ("name", "problem"),
    [
        ("no_input_size", "metadata input_size None is not an integer >= 32"),
        ("linear", "not a NeuroLoc module"),
    ],
)
def test_files_with_copied_or_incomplete_metadata_are_refused_in_one_line(damaged_models, name, problem):
    with pytest.raises(NeuroLocError, match=f"{name}.pt: {problem}"):
        Localizer(damaged_models[name])
