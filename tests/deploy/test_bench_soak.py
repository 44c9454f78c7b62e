"""`wayfast bench soak`'s measures: memory growth past the warm-up, descriptors, recordings read back whole."""
import os
import subprocess
import sys

import pytest
from mcap.writer import Writer

from deploy.bench_soak import (fd_kinds, fds_after_warmup, fds_grown, growth_mb_per_h, plot_services, print_table,
                               proc_sample, readable)


def test_growth_is_the_slope_after_the_warm_up():
    warmup = [(t, 100.0 + 50.0 * t / 300.0, 10) for t in range(0, 300, 60)]  # caches filling: 50 MB in 5 min
    steady = [(t, 150.0 + 30.0 * (t - 300) / 3600.0, 10) for t in range(300, 3900, 60)]  # then 30 MB/h
    assert growth_mb_per_h(warmup + steady, warmup_s=300.0) == pytest.approx(30.0, abs=0.01)
    assert growth_mb_per_h(warmup + steady, warmup_s=0.0) > 35.0  # the warm-up counted would mislead
    assert growth_mb_per_h(steady[:2], warmup_s=0.0) is None  # too few samples to say


def test_a_process_is_sampled_and_a_gone_one_is_not():
    mine = proc_sample(os.getpid())
    assert mine["rss_mb"] > 10 and mine["fds"] > 2
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    assert proc_sample(child.pid) is None


def test_descriptors_a_process_opened_since_its_first_sample_are_named_by_kind(tmp_path):
    first = fd_kinds(os.getpid())
    r, w = os.pipe()
    log = open(tmp_path / "service.log", "w")
    try:
        grown = fds_grown(first, fd_kinds(os.getpid()))
    finally:
        os.close(r)
        os.close(w)
        log.close()
    assert grown == {"pipe": 2, str(tmp_path / "service.log"): 1}
    assert fds_grown(first, fd_kinds(os.getpid())) == {}  # closed again: nothing left over


def test_descriptors_are_judged_from_the_end_of_the_warm_up_and_the_report_plots(tmp_path, capsys):
    # A peer's shared-memory segment is mapped at its first large message (minute 1), then nothing opens.
    samples = [(60.0 * m, 300.0 + m, 40 if m < 1 else 44) for m in range(0, 12)]
    assert fds_after_warmup(samples, warmup_s=300.0) == 44
    assert fds_after_warmup(samples, warmup_s=3600.0) is None  # a soak shorter than its warm-up
    service = {"samples": 12, "rss_mb_first": 300.0, "rss_mb_last": 311.0, "rss_growth_mb_per_h": 60.0,
               "fds_first": 40, "fds_settled": 44, "fds_last": 44, "fds_max": 44, "restarts": 0, "fds_grown": {},
               "series": {"t_s": [s[0] for s in samples], "rss_mb": [s[1] for s in samples],
                          "fds": [s[2] for s in samples], "shmem_mb": [16.0] * 12}}
    report = {"minutes": 12, "warmup_minutes": 5, "missions": 3, "scenario": "mixed", "outcomes": {"reached": 3},
              "services": {"sim": service}, "recordings": 3, "recordings_readable": 3, "recording_messages": 9,
              "targets_met": {"file descriptors flat": True}}
    plot_services(report, tmp_path / "soak.png")
    assert (tmp_path / "soak.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    print_table(report)
    assert "40/  44/44" in capsys.readouterr().out


def test_a_whole_recording_reads_and_a_torn_one_does_not(tmp_path):
    path = tmp_path / "whole.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("wayfast.State", "jsonschema", b"{}")
        channel = w.register_channel("wayfast/wf1/state", "json", schema)
        for i in range(100):
            w.add_message(channel, log_time=i, publish_time=i, data=b'{"x": %d}' % i)
        w.finish()
    assert readable(str(path)) == {"path": str(path), "readable": True, "messages": 100}
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # a writer killed mid-file
    result = readable(str(torn))
    assert not result["readable"] and result["error"], result
