"""`neuroloc bench soak`: a short soak of the untrained tiny model, its JSON summary."""

import json

from neuroloc_ros.bench.soak import CHANGES, NODE_COUNTS
from neuroloc_ros.cli import main


def test_short_soak_serves_rejects_bad_frames_and_applies_parameter_changes(tiny_model, ros_domain, capsys):
    # A fixed rate (the measured one depends on the machine's load): 9 s at 20 Hz, 1 frame in 8 bad.
    argv = ["bench", "soak", "--minutes", "0.15", "--rate", "20", "--json", "--model", str(tiny_model)]
    assert main([*argv, "--domain-id", str(ros_domain)]) == 0
    result = json.loads(capsys.readouterr().out)

    for key in ("rate_hz", "sustained_hz", "windows", "rss_growth_mb", "p99_drift_pct", "counts", "crashes"):
        assert key in result
    assert result["crashes"] == 0
    assert result["exit_code"] == 0
    assert set(result["goals_met"]) == {"rss_growth_mb", "p99_drift_pct", "crashes"}
    assert result["goals_met"]["crashes"]
    assert result["sustained_hz"] is None  # not measured when --rate is given
    assert result["rate_hz"] == 20.0
    # Short runs still have two windows, each with poses, latencies and RSS samples.
    assert len(result["windows"]) == 2
    for window in result["windows"]:
        assert window["served"] > 0
        assert 0 < window["latency_ms_p50"] <= window["latency_ms_p99"]
        assert window["rss_mb"] > 0
    assert isinstance(result["rss_growth_mb"], float)
    assert isinstance(result["p99_drift_pct"], float)

    counts = result["counts"]
    assert set(NODE_COUNTS) <= set(counts)
    assert counts["sent"] > counts["bad_sent"] > 0
    assert counts["served"] > 0
    assert counts["poses"] > 0
    assert counts["rejected"] > 0
    assert counts["failed"] == 0
    assert counts["gated"] == 0
    # Every frame the node took was served, rejected or dropped; the bad ones are never served.
    assert counts["served"] + counts["rejected"] + counts["dropped"] <= counts["received"]
    assert counts["served"] <= counts["sent"] - counts["bad_sent"]

    # The run is short enough that each change of CHANGES is made once, and each as expected.
    assert counts["param_changes"] == len(CHANGES)
    assert counts["param_accepted"] == sum(valid for _, _, valid in CHANGES) > 0
    refused = len(CHANGES) - counts["param_accepted"]
    assert counts["param_invalid_refused"] == counts["param_refused"] == refused > 0
    assert counts["param_unexpected"] == 0
    assert [(c["name"], c["accepted"]) for c in result["parameter_changes"]] == [
        (name, valid) for name, _, valid in CHANGES
    ]
