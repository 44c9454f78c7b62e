"""`wayfast bench transport` on a few messages: every message arrives and each side reports its work."""
from deploy.bench_transport import measure


def test_measure_reports_latency_and_codec_work():
    for kind in ("map", "raw_map"):
        r = measure(kind, count=10, period=0.01)
        assert r["received"] == r["sent"] == 10, kind
        assert 0 < r["p50_us"] <= r["p99_us"], kind
        assert r["encode_p50_us"] > 0 and r["decode_p50_us"] > 0, kind
        assert r["mb_per_s"] > 0


def test_camera_frames_through_tcp_and_through_shared_memory_report_each_sides_cpu():
    for shared_memory in (False, True):
        r = measure("frame", count=10, period=1 / 15, shared_memory=shared_memory)
        assert r["received"] == r["sent"] == 10, shared_memory
        assert 0 < r["p50_us"] <= r["p99_us"], shared_memory
        assert r["sender_cpu_ms_per_msg"] > 0 and r["receiver_cpu_ms_per_msg"] > 0, shared_memory
