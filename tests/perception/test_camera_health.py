"""A frozen camera (the same buffer, freshly stamped, while the robot drives or turns) is told from a still
robot's identical rendered frames; a repeat while moving is dropped at once, called frozen after a while."""
import numpy as np
import pytest

from services.perception.camera_health import CameraHealth


def frame(seed: int):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (24, 32, 3), dtype=np.uint8), rng.integers(300, 5000, (24, 32)).astype(np.uint16)


def health():
    return CameraHealth(frozen_after_s=0.3, moving_speed=0.1, moving_turn_rate=0.1)


def test_identical_frames_from_a_still_robot_are_fine():
    h, (rgb, depth) = health(), frame(0)
    for i in range(100):  # 6.7 s at 15 Hz, the estimate's speeds a little off zero
        assert h.check(rgb, depth, i / 15, v=0.02, omega=-0.03) == "fresh"


@pytest.mark.parametrize("v, omega", [(1.0, 0.0), (0.0, 0.5), (-0.4, 0.0)])
def test_identical_frames_while_the_robot_drives_or_turns_are_frozen_after_a_while(v, omega):
    h, (rgb, depth) = health(), frame(1)
    assert h.check(rgb, depth, 0.0, 0.0, 0.0) == "fresh"  # standing
    assert h.check(rgb, depth, 1.0, v, omega) == "repeated"  # moving, the same picture: no news, no map
    assert h.check(rgb, depth, 1.2, v, omega) == "repeated"  # not frozen yet
    assert h.check(rgb, depth, 1.3, v, omega) == "frozen" and h.reason.startswith("frozen")
    rgb2, depth2 = frame(2)
    assert h.check(rgb2, depth2, 1.4, v, omega) == "fresh"  # new content: the camera is back
    assert h.check(rgb2, depth2, 1.5, v, omega) == "repeated"
    assert h.check(rgb2, depth2, 1.7, v, omega) == "frozen"  # counted from the content's first frame (1.4)


def test_stopping_restarts_the_count():
    h, (rgb, depth) = health(), frame(3)
    assert h.check(rgb, depth, 0.0, 1.0, 0.0) == "fresh"
    assert h.check(rgb, depth, 0.2, 0.0, 0.0) == "fresh"
    assert h.check(rgb, depth, 0.4, 1.0, 0.0) == "repeated"
    assert h.check(rgb, depth, 0.6, 1.0, 0.0) == "repeated"  # 0.2 s since moving again: not frozen


def test_depth_alone_repeating_is_not_frozen():
    h, (rgb, depth) = health(), frame(4)
    for i in range(10):
        rgb_i, _ = frame(10 + i)
        assert h.check(rgb_i, depth, 0.1 * i, 1.0, 0.0) == "fresh"
