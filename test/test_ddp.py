"""Two CPU processes under torchrun (gloo): parameters and buffers (Hebbian storage, BatchNorm) agree."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.train


WORKER = Path(__file__).with_name("ddp_worker.py")
TORCHRUN = Path(sys.executable).with_name("torchrun")


def test_two_ranks_end_with_identical_parameters_storage_and_statistics(synth_scene: Path, tmp_path: Path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [
        str(TORCHRUN),
        "--standalone",
        "--nproc_per_node",
        "2",
        str(WORKER),
        str(synth_scene),
        str(tmp_path),
    ]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    assert [r["world_size"] for r in ranks] == [2, 2]
    # 24 training frames: 12 per rank, 3 steps of 4
    assert [r["steps"] for r in ranks] == [3, 3]
    a, b = ranks[0]["state"], ranks[1]["state"]
    assert a.keys() == b.keys()
    for name, tensor in a.items():
        assert torch.equal(tensor, b[name]), name
    memory = a["hebbian.memory"]
    assert memory.abs().sum() > 0
    assert (tmp_path / "run" / "last.pt").is_file()
