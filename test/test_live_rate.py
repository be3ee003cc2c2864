"""Issue 17: the live path keeps up: the demo bag at its recorded 10 Hz through a real node.

The goal (>= 98 % of the frames served on an otherwise idle 2-core machine) lives in the benchmark
(`make demo`); here a loaded CI machine is allowed to drop up to a quarter of them.
"""

from __future__ import annotations

import os
from pathlib import Path

from neuroloc_ros import bags
from neuroloc_ros.replay import format_live, replay
from neuroloc_ros.resources import bundled
from neuroloc_ros.sitemap.pipeline import MAP_BESIDE_MODEL

FRAMES = 40
MIN_SERVED = 0.75


def test_the_demo_bag_at_10_hz_is_served(ros_domain: int, tmp_path: Path) -> None:
    result = replay(
        bundled("bags/demo"),
        bundled("models/demo.pt"),
        bags.IMAGE_TOPIC,
        bags.GT_TOPIC,
        tmp_path / "live",
        max_frames=FRAMES,
        site_map=MAP_BESIDE_MODEL,
        progress=False,
        compare_in_process=True,
    )
    live = result.live
    assert live["sent"] == FRAMES
    assert 9.0 < live["input_rate_hz"] < 11.0
    assert live["served"] >= MIN_SERVED * FRAMES, live
    # The same frames through the node's model and map in this process, beside the live latency.
    assert 0.0 < live["in_process_p50_ms"] <= live["in_process_p90_ms"]
    assert live["live_over_in_process_p50_ms"] == live["latency_p50_ms"] - live["in_process_p50_ms"]
    assert "in one process, the same frames" in format_live(live)
    log = (tmp_path / "live" / "node.log").read_text()
    assert "runs in fp32" in log or "runs in bf16" not in log  # the precision line, on either kind of CPU
    if "OMP_NUM_THREADS" not in os.environ:  # else torch's count, no probe
        assert "inference threads" in log
