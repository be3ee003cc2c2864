"""`neuroloc bench bag`'s rounds, and Localizer's TorchScript calls outside the profiling executor."""

import numpy as np
import torch

from neuroloc_ros.bench import bag as bench_bag
from neuroloc_ros.modelfile.localizer import Localizer


def test_the_sides_take_turns_going_first_and_each_round_has_its_ratio(monkeypatch, tmp_path):
    calls = []
    speeds = iter([2.0, 1.0, 1.0, 3.0, 2.0, 4.0])  # seconds of bare / frames per second of bag-eval

    def bare_seconds(model, images, batch_size):
        calls.append("bare")
        return len(images) / next(speeds)

    class Result:
        def __init__(self) -> None:
            self.frames, self.seconds = 4, 4 / next(speeds)

    def bag_eval(*args, **kwargs):
        calls.append("ours")
        return Result()

    monkeypatch.setattr(bench_bag, "bare_seconds", bare_seconds)
    monkeypatch.setattr("neuroloc_ros.bag_eval.bag_eval", bag_eval)
    bag = bench_bag.generated_bag(tmp_path / "bag", 4)
    result = bench_bag.measure(bag, tmp_path / "unused.pt", "/camera/image_raw", 2, 3)
    assert calls == ["bare", "ours", "ours", "bare", "bare", "ours"]
    assert result["bare_model_fps_rounds"] == [2.0, 3.0, 2.0]
    assert result["bag_eval_fps_rounds"] == [1.0, 1.0, 4.0]
    assert result["median_round_ratio"] == 0.5
    assert result["ratio"] == 4.0 / 3.0


def test_torchscript_runs_outside_the_profiling_executor_on_the_cpu(tiny_model):
    loc = Localizer(tiny_model)
    seen = []
    real = loc.module

    class Spy:
        def __call__(self, rgb):
            seen.append(torch._C._get_graph_executor_optimize())
            return real(rgb)

    loc.module = Spy()
    loc.predict(np.zeros((64, 64, 3), np.uint8))
    assert seen == [False]
    assert torch._C._get_graph_executor_optimize()  # restored for everything else in the process


def test_with_json_stdout_is_the_json_and_what_loading_said_goes_to_stderr(tiny_model, capsys, monkeypatch):
    import json

    from neuroloc_ros.cli import main

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)  # the thread probe runs and says so
    args = ["bench", "bag", "--frames", "2", "--rounds", "1", "--batch-size", "2", "--model", str(tiny_model)]
    assert main([*args, "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["frames"] == 2
    assert "inference threads" in err
    assert "gating: kept" in err
    assert main(args) == 0  # without --json the same lines are part of the report on stdout
    out, _ = capsys.readouterr()
    assert "inference threads" in out
    assert "ratio bag-eval / bare" in out
