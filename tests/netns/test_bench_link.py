"""`wayfast bench link` in namespaces: what crosses the field link, and what gives way when it is slow.

The operator view is made large (full width, high JPEG quality) so that it asks for more than the
capped link carries; state and goal status must keep flowing while the view's rate drops."""
import json
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.netns, pytest.mark.slow]

CAP_BYTES_PER_S = 512_000 / 8


def test_link_budget_and_degradation_under_a_cap(tmp_path):
    out = tmp_path / "link.json"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli", "bench", "link", "--model", "geometric",
                           "--view-hz", "10", "--view-width", "424", "--view-quality", "95", "--cap", "512kbit",
                           "--seconds", "10", "--out", str(tmp_path / "bench"), "--json", str(out)],
                          capture_output=True, text=True, timeout=600)
    # All of stderr: the error (which wait ran out) comes before the service logs' tails.
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr
    r = json.loads(out.read_text())
    assert set(r) >= {"goal_rtt_ms_p50", "state_hz_at_laptop", "link_bytes_per_s", "capped"}
    assert r["goal_round_trips"] == 20 and 0 < r["goal_rtt_ms_p50"] < 1000
    assert r["link_bytes_per_s"] < 2e6  # even with the large view: the control loop never crosses
    assert r["image_hz_at_laptop"] > 0.5 and r["state_hz_at_laptop"] > 10
    capped = r["capped"]
    assert capped["link_bytes_per_s"] < 1.2 * CAP_BYTES_PER_S  # the cap really held
    assert capped["image_hz_at_laptop"] < 0.7 * r["image_hz_at_laptop"], r  # the view gives way
    assert capped["state_hz_at_laptop"] > 0.8 * r["state_hz_at_laptop"], r  # state keeps flowing
    assert capped["goal_status_hz"] > 0.3, r
    from common.traversability.models import DEFAULT_CHECKPOINT

    # A learner on the laptop subscribes: state keeps flowing. Its frames, droppable and low priority like
    # the large view that fills this link, may give way entirely (bench link waited for the first one).
    frames = r["learner_frames"]
    assert "learner_frames_hz" in frames and frames["state_hz_at_laptop"] > 0.8 * r["state_hz_at_laptop"], frames
    push = r["push"]["patch"]  # a learner's decoder round, pushed across the capped link as a patch
    assert push["bytes"] < DEFAULT_CHECKPOINT.stat().st_size / 10, push
    assert push["state_hz_at_laptop"] > 0.8 * r["state_hz_at_laptop"], push  # state keeps flowing meanwhile
    assert push["error"] is None and push["goal_rtt_ms_p50"] is not None, push  # it landed, and goals got through
