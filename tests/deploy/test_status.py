"""`wayfast status` lines: CPU use, the main rate against its target (flagged when short), latencies."""
from common.messages import Diagnostics
from deploy.commands import _service_line, rate_targets


def test_a_rate_short_of_its_target_is_flagged():
    d = Diagnostics(service="perception", rates_hz={"pub/traversability": 3.0}, latencies_ms={"inference": 180.0},
                    detail={"cpu_percent": 97.5, "rate_targets_hz": {"pub/traversability": 5.0}})
    targets = rate_targets(d)
    assert targets == [{"rate": "pub/traversability", "hz": 3.0, "target_hz": 5.0, "low": True}]
    line = _service_line("perception", {"up": True, "status": "ok", "detail": d.detail, "targets": targets,
                                        "rates_hz": d.rates_hz, "latencies_ms": d.latencies_ms, "counters": {}},
                         red=lambda text, flagged: f"<{text}>" if flagged else text)
    assert "98%" in line and "<pub/traversability 3.0/5 Hz LOW>" in line and "inference 180 ms" in line


def test_a_rate_that_keeps_up_is_not_flagged():
    d = Diagnostics(service="controller", rates_hz={"pub/cmd_vel": 9.0}, detail={"rate_targets_hz": {"pub/cmd_vel": 10.0}})
    assert not rate_targets(d)[0]["low"]  # 90 % of the target


def test_a_latency_over_its_budget_is_flagged():
    d = Diagnostics(service="controller", rates_hz={"pub/cmd_vel": 10.0}, latencies_ms={"solve": 144.8, "frame_to_cmd": 200.0},
                    detail={"latency_targets_ms": {"solve": 100.0, "frame_to_cmd": 250.0}})
    line = _service_line("controller", {"up": True, "status": "ok", "detail": d.detail, "targets": rate_targets(d),
                                        "rates_hz": d.rates_hz, "latencies_ms": d.latencies_ms, "counters": {}},
                         red=lambda text, flagged: f"<{text}>" if flagged else text)
    assert "<solve 145/100 ms OVER>" in line and "frame_to_cmd 200/250 ms" in line
    assert "<frame_to_cmd" not in line
