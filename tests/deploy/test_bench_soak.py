"""`wayfast bench soak`'s measures: memory growth past the warm-up, descriptors, recordings read back whole."""
import os
import subprocess
import sys

import pytest
from mcap.writer import Writer

from deploy.bench_soak import growth_mb_per_h, proc_sample, readable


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
