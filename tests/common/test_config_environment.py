"""Settings built in code read only what was written; the environment only when asked (load_settings,
from_environment)."""
import threading

import pytest

from common.config import ServiceSettings, load_settings


class _Demo(ServiceSettings):
    samples: int = 10
    device: str = "auto"


@pytest.fixture
def env(monkeypatch):
    for name, value in {"WAYFAST_DEMO_SAMPLES": "30", "WAYFAST_DEMO_ZENOH__LISTEN": '["tcp/127.0.0.1:3"]',
                        "WAYFAST_DEMO_ROBOT": "from-env", "WAYFAST_SAMPLES": "31", "WAYFAST_ROBOT": "bare-env",
                        "WAYFAST_ZENOH__MODE": "router", "WAYFAST_PROFILE": "no-such-profile"}.items():
        monkeypatch.setenv(name, value)


@pytest.fixture
def profile(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("robot: r7\nzenoh: {connect: ['tcp/127.0.0.1:1']}\ndemo: {samples: 20, device: cuda}\n")
    return path


def test_direct_construction_ignores_the_environment(env):
    s = _Demo(samples=4096)
    assert s == _Demo.model_construct(samples=4096)  # what was written, then the defaults
    assert s.model_fields_set == {"samples"}
    d = _Demo()
    assert (d.samples, d.robot, d.zenoh.mode, d.zenoh.listen) == (10, "wf1", "peer", [])
    assert ServiceSettings().robot == "wf1"


def test_service_settings_ignore_the_environment(monkeypatch):
    from services.controller.settings import ControllerSettings  # the case

    default = ControllerSettings.model_fields["device"].default
    other = "cpu" if default != "cpu" else "cuda"
    for prefix in ("WAYFAST_", "WAYFAST_CONTROLLER_"):
        monkeypatch.setenv(prefix + "SAMPLES", "7")
        monkeypatch.setenv(prefix + "DEVICE", other)
    s = ControllerSettings(samples=4096)
    assert s.samples == 4096 and s.device == default
    s = ControllerSettings.from_environment("controller", samples=4096)
    assert s.samples == 4096 and s.device == other
    assert ControllerSettings.from_environment("controller").samples == 7


def test_an_env_prefix_in_code_points_at_the_explicit_way(env):
    with pytest.raises(TypeError, match="from_environment"):
        _Demo(_env_prefix="WAYFAST_DEMO_")


def test_load_settings_env_beats_profile_and_command_line_beats_env(env, profile):
    s = load_settings(_Demo, "demo", profile)
    assert s.samples == 30 and s.robot == "from-env"  # environment over profile
    assert s.device == "cuda" and s.zenoh.connect == ["tcp/127.0.0.1:1"]  # profile where the environment is silent
    assert s.zenoh.listen == ["tcp/127.0.0.1:3"] and s.zenoh.mode == "peer"  # nested with __; the bare prefix is not read
    s = load_settings(_Demo, "demo", profile, ["samples=40", "zenoh.listen=[tcp/127.0.0.1:2]"])
    assert s.samples == 40 and s.zenoh.listen == ["tcp/127.0.0.1:2"] and s.robot == "from-env"
    with pytest.raises(FileNotFoundError):
        load_settings(_Demo, "demo")  # no profile named: $WAYFAST_PROFILE, as before
    # and what a loader did leaks into nothing built in code afterwards
    assert _Demo().samples == 10 and _Demo().device == "auto"


def test_from_environment_is_the_explicit_opt_in(env, profile):
    s = _Demo.from_environment("demo", samples=4096)
    assert s.samples == 4096 and s.robot == "from-env" and s.zenoh.listen == ["tcp/127.0.0.1:3"]
    assert s.device == "auto"  # no profile is read
    assert _Demo.from_environment("demo").samples == 30
    assert _Demo.from_environment("other").samples == 10  # another service's prefix
    with pytest.raises(ValueError, match="sampels"):
        _Demo.from_environment("demo", sampels=1)  # typos still fail loudly


def test_loading_in_one_thread_leaks_into_no_other(env, profile):
    # One thread is in the middle of load_settings while another builds settings in code.
    results, ready, done = [], threading.Event(), threading.Event()

    class _Slow(_Demo):
        def __init__(self, **values):
            ready.set()
            done.wait(10)
            super().__init__(**values)

    t = threading.Thread(target=lambda: results.append(load_settings(_Slow, "demo", profile).samples))
    t.start()
    try:
        assert ready.wait(10)
        assert _Demo().samples == 10 and _Demo().robot == "wf1"
    finally:
        done.set()
        t.join(10)
    assert results == [30]
