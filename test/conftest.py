"""Shared fixtures: ROS isolation (own domain, loopback discovery) and small real artefacts."""

import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
DOMAIN_LOCKS = Path("/tmp/neuroloc_ros_domains")

# Every process a test starts inherits loopback-only discovery.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


@pytest.fixture
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """A ROS_DOMAIN_ID no other test on this machine holds, exported to child processes.

    Domains are claimed with a file lock, so concurrent pytest sessions never share one.
    """
    DOMAIN_LOCKS.mkdir(exist_ok=True)
    for domain in range(1, 101):
        handle = (DOMAIN_LOCKS / f"{domain}.lock").open("w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            continue
        monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
        monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        try:
            yield domain
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
            handle.close()
        return
    pytest.fail("no free ROS domain id in 1..100")
