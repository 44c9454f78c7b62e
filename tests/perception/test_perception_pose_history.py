"""Pose at a frame stamp from the estimator's recent states."""
import math

import pytest

from common.messages import Pose3
from services.perception.pose_history import PoseHistory


def test_interpolates_position_and_wraps_yaw():
    h = PoseHistory(keep_s=2.0, max_gap_s=0.2)
    h.add(10.0, Pose3(x=0.0, y=1.0, yaw=math.pi - 0.1))
    h.add(10.1, Pose3(x=1.0, y=1.0, yaw=-math.pi + 0.1))  # crossed +-pi: 0.2 rad of turning, not 2pi - 0.2
    p = h.at(10.025)
    assert p.x == pytest.approx(0.25) and p.y == pytest.approx(1.0)
    assert p.yaw == pytest.approx(math.pi - 0.05)
    assert h.at(10.1).x == pytest.approx(1.0)


def test_holds_the_ends_only_within_the_gap_and_forgets_old_states():
    h = PoseHistory(keep_s=1.0, max_gap_s=0.2)
    assert h.at(5.0) is None
    for i in range(40):
        h.add(i * 0.05, Pose3(x=i * 0.05))
    assert len(h) in (20, 21)  # 1 s of 20 Hz states
    assert h.at(1.95 + 0.15).x == pytest.approx(1.95)
    assert h.at(1.95 + 0.3) is None and h.at(0.0) is None
    h.add(0.3, Pose3(x=-1.0))  # the clock went back (sim reset): start over
    assert len(h) == 1 and h.at(0.3).x == -1.0


def test_a_long_gap_between_states_gives_no_pose():
    h = PoseHistory(keep_s=5.0, max_gap_s=0.2)
    h.add(0.0, Pose3())
    h.add(1.0, Pose3(x=1.0))
    assert h.at(0.5) is None
