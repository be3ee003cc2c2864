"""Issue 26 item 7: raw camera images reach the node, counted where the node can know it.

A raw 640 x 480 rgb8 Image is 921 kB on the wire, more than Fast DDS's default 512 KiB
shared-memory segment: from a same-host best-effort publisher only 11 and 16 of 40 such frames
reached the node, and its /diagnostics said `dropped: 0`. With the shipped profile
(config/fastdds_images.xml, read by both processes) every frame arrives. The count is the node's own
/diagnostics `received` against the frames sent; the shared-memory segments both processes map show
that the profile is the one in effect (without it the test fails on the count: docs/node.md).
"""

import os
from pathlib import Path

import numpy as np
import pytest

from neuroloc_ros.ros_client import (
    ImagePlayer,
    NodeProcess,
    dds_environment,
    node_command,
    shipped_dds_profile,
)

FRAMES = 100
HZ = 10.0
VGA = (480, 640)
# The profile's segment_size (config/fastdds_images.xml); Fast DDS's default is 512 KiB.
SEGMENT_BYTES = 32 * 1024 * 1024
PROFILE = shipped_dds_profile()


def shm_segments(pid: int) -> dict[str, int]:
    """The Fast DDS shared-memory segments a process maps: file name -> size in bytes."""
    segments = {}
    for line in Path(f"/proc/{pid}/maps").read_text().splitlines():
        path = line.split(maxsplit=5)[-1] if len(line.split()) >= 6 else ""
        name = Path(path).name
        if path.startswith("/dev/shm/fastrtps_") and not name.startswith("fastrtps_port"):
            segments[name] = Path(path).stat().st_size
    return segments


def test_raw_vga_frames_at_10_hz_best_effort_all_reach_the_node(ros_domain: int, tiny_model: Path) -> None:
    params = {"model_path": tiny_model, "map_path": "none", "num_threads": 1, "min_confidence": 0.0}
    params |= {"max_jump_m": 0.0, "max_jump_deg": 0.0}
    env = dds_environment(profile=PROFILE) | {"OMP_NUM_THREADS": "1"}
    proc = NodeProcess(node_command(params), env)
    player = ImagePlayer("raw_transport_probe", ros_domain, dds_profile=PROFILE)
    try:
        rng = np.random.default_rng(0)
        player.set_image(rng.integers(0, 256, (60, 80, 3), dtype=np.uint8))
        player.warm_up(proc, poses=2, timeout=60.0)
        vga = rng.integers(0, 256, (*VGA, 3), dtype=np.uint8)
        row = player.measure(vga, HZ, FRAMES)
        node_segments, own_segments = shm_segments(proc.pid), shm_segments(os.getpid())
        proc.check_alive()
    finally:
        player.close()
        output = proc.output()
        proc.stop()
    print(row)
    assert row["message_bytes"] == 640 * 480 * 3
    assert row["sent"] == FRAMES
    assert row["received"] >= 0.99 * FRAMES, (
        f"only {row['received']} of {FRAMES} raw VGA frames reached the node (profile {PROFILE}): {row}"
    )
    assert row["node_rejected"] == 0, output[-2000:]
    assert row["poses"] > 0  # the node served them too (its drops are its own: node_dropped)
    # Both sides of the transfer run with the profile's segment, not Fast DDS's 512 KiB one.
    assert max(node_segments.values(), default=0) >= SEGMENT_BYTES, node_segments
    assert max(own_segments.values(), default=0) >= SEGMENT_BYTES, own_segments


def test_a_users_profiles_file_wins_and_none_means_fast_dds_defaults(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    for name in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION"):
        monkeypatch.delenv(name, raising=False)
    shipped = dds_environment()
    assert shipped["FASTRTPS_DEFAULT_PROFILES_FILE"] == shipped["FASTDDS_DEFAULT_PROFILES_FILE"]
    assert Path(shipped["FASTRTPS_DEFAULT_PROFILES_FILE"]) == PROFILE.resolve()
    own = tmp_path / "mine.xml"
    own.write_text("<profiles/>")
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", str(own))
    assert dds_environment()["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(own)
    assert "FASTDDS_DEFAULT_PROFILES_FILE" not in dds_environment()
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in dds_environment(profile=None)
    monkeypatch.delenv("FASTRTPS_DEFAULT_PROFILES_FILE")
    monkeypatch.setenv("RMW_IMPLEMENTATION", "rmw_cyclonedds_cpp")
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in dds_environment()
