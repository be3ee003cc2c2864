"""`neuroloc bench refine` times the refined path at the thread count it is given."""

import pytest

from neuroloc_ros.bench.refine import refine_timings
from neuroloc_ros.resources import bundled


@pytest.mark.parametrize("threads", [1, 2])
def test_the_figures_come_at_the_asked_thread_count(monkeypatch, threads):
    from neuroloc_ros import bags

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)  # Localizer's probe would pick its own count
    images = []
    for _, msg in bags.iter_messages(bundled("bags/demo"), bags.IMAGE_TOPIC):
        images.append(bags.rgb_of(msg))
        if len(images) == 2:
            break
    result = refine_timings(bundled("models/demo.pt"), bundled("models/demo.map"), images, threads)
    assert (result["threads"], result["runtime_threads"]) == (threads, threads)
    assert result["images"] == 2
    assert 0 < result["model_ms"] < result["locate_ms_p50"] * 10
    assert result["map_keyframes"] > 0
