"""`wayfast bench stack`'s figures from what a client receives (the run itself is a benchmark, not a test)."""
from types import SimpleNamespace

import numpy as np

from common.keys import Keys
from common.messages import CmdVel, Diagnostics, TraversabilityMap
from deploy.bench_stack import StackWatch, counter_delta, figures, service_figures


def diag(service, hz, target, counters=None, cpu=50.0):
    return Diagnostics(service=service, rates_hz={"pub/x": hz}, counters=counters or {},
                       detail={"cpu_percent": cpu, "rate_targets_hz": {"pub/x": target}, "cpu_budget": "1 thread"})


def test_counters_grow_across_a_restart():
    reports = [diag("p", 1, 1, {"frames/stale": n}) for n in (3, 5, 1, 2)]  # restarted after 5
    assert counter_delta(reports, "frames/stale") == 2 + 1 + 1


def test_rate_against_target_flags_a_service_that_does_not_keep_up():
    f = service_figures([diag("p", 3.0, 5.0), diag("p", 4.0, 5.0)])
    assert f["rates"]["pub/x"] == {"hz": 3.5, "target_hz": 5.0, "share": 0.7, "keeps_up": False}
    assert f["cpu_percent_mean"] == 50.0 and f["cpu_budget"] == "1 thread"


class FakeSession:
    """Takes the watch's subscriptions; the test calls its handlers as Zenoh would."""

    def declare_subscriber(self, key, handler):
        return SimpleNamespace(undeclare=lambda: None)


def test_frame_to_cmd_from_command_stamps_on_the_sim_clock():
    watch = StackWatch(FakeSession(), Keys("t"))
    watch.recording, watch.sim_time = True, 10.0
    for stamp in (9.8, 9.9, None, 20.0):  # 20.0: a frame from before a sim reset is no sample
        watch._on_cmd(CmdVel(v=0.0, omega=0.0, source_stamp=stamp))
    report = figures(watch, 30.0, [])
    assert report["frame_to_cmd_samples"] == 2 and report["commands"] == 4
    assert 100.0 <= report["frame_to_cmd_ms_p50"] <= 200.0
    assert report["stale_map_stops"] == 0 and report["perception_hz"] is None
    assert list(report["targets_met"].values()) == [False, True]  # no perception reports; 150 ms p50


def test_where_frame_to_cmd_goes_maps_age_on_arrival_and_how_long_each_is_planned_on():
    watch = StackWatch(FakeSession(), Keys("t"))
    watch.recording, watch.sim_time = True, 10.3
    watch._on_map(TraversabilityMap(kind="image", mu=np.zeros((2, 2), np.float32), source_stamp=10.0))
    for now in (10.35, 10.45):  # planned on that map 50 and 150 ms after it arrived
        watch.sim_time = now
        watch._on_cmd(CmdVel(v=0.0, omega=0.0, source_stamp=10.0))
    perception = Diagnostics(service="perception", latencies_ms={"inference": 180.0, "frame_age": 90.0})
    watch._on_diag(perception)
    report = figures(watch, 30.0, [])
    assert abs(report["frame_to_map_ms_p50"] - 300.0) < 1e-6 and abs(report["map_to_cmd_ms_p50"] - 100.0) < 1e-6
    assert report["inference_ms_p50"] == 180.0 and report["frame_age_ms_p50"] == 90.0 and report["solve_ms_p50"] is None
