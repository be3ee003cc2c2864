"""`neuroloc bench node`'s bare model runs at the thread count the node is given, not its own probe's."""

import numpy as np
import pytest

from neuroloc_ros.bench.node import BareModel


@pytest.mark.parametrize("threads", [1, 2])
def test_the_bare_model_runs_at_the_nodes_thread_count(tiny_model, monkeypatch, threads):
    import torch

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)  # Localizer would otherwise probe and pick its own
    bare = BareModel(tiny_model, np.zeros((48, 64, 3), np.uint8), threads)
    bare.sample(3)
    assert len(bare.times) == 3
    assert bare.median_ms > 0
    assert bare.localizer.num_threads == threads
    bare.localizer.predict(np.zeros((48, 64, 3), np.uint8))
    assert torch.get_num_threads() == threads
