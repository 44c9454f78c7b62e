"""The sim's sensor faults (services.sim.faults), message by message, and the `sim/fault` queryable."""
import math

import numpy as np
import pytest

from common.codec import DecodeError, decode, encode, encoding_for
from common.messages import CameraInfo, GnssFix, Imu, RgbdFrame
from services.sim.faults import ACCEL_FULL_SCALE, GYRO_FULL_SCALE, FaultInjector


def fix():
    return GnssFix(position=np.array([1.0, 2.0, 0.0]), covariance=np.eye(3) * 0.01)


def imu():
    return Imu(angular_velocity=np.array([0.0, 0.0, 0.1]), linear_acceleration=np.array([0.0, 0.0, 9.81]),
               roll=0.01, pitch=0.02, compass_yaw=0.3)


def rgbd(value: int):
    cam = CameraInfo(fx=100, fy=100, cx=16, cy=12, width=32, height=24)
    return RgbdFrame(rgb=np.full((24, 32, 3), value, np.uint8), depth=np.full((24, 32), 1000 + value, np.uint16),
                     camera=cam, T_base_camera=np.eye(4))


def test_gnss_loss_drops_fixes_for_its_duration_only():
    f = FaultInjector(0)
    f.start("gnss_loss", now=10.0, duration=15.0)
    assert f.gnss(fix(), 9.9) is not None
    assert f.gnss(fix(), 10.0) is None and f.gnss(fix(), 24.9) is None
    assert f.gnss(fix(), 25.0) is not None
    assert f.active(25.0) == []


def test_gnss_jumps_are_5_to_20_m_on_about_half_the_fixes():
    f = FaultInjector(1)
    f.start("gnss_jump", now=0.0, duration=100.0)
    offsets = [np.linalg.norm(f.gnss(fix(), 1.0).position - fix().position) for _ in range(400)]
    jumped = [d for d in offsets if d > 0]
    assert 0.4 < len(jumped) / len(offsets) < 0.6
    assert 5.0 <= min(jumped) and max(jumped) <= 20.0


def test_imu_nan_is_refused_by_the_receiver_and_saturation_is_full_scale():
    f = FaultInjector(2)
    f.start("imu_nan", now=0.0, duration=1.0)
    bad = f.imu(imu(), 0.5)
    assert math.isnan(bad.roll) and np.isnan(bad.angular_velocity).all()
    with pytest.raises(DecodeError):  # what the estimator's subscriber does with it
        decode(encode(bad), Imu, encoding_for(Imu))
    assert f.imu(imu(), 1.0).roll == pytest.approx(0.01)
    f.start("imu_saturation", now=2.0, duration=1.0)
    sat = f.imu(imu(), 2.5)
    assert np.allclose(np.abs(sat.angular_velocity), GYRO_FULL_SCALE)
    assert np.allclose(np.abs(sat.linear_acceleration), ACCEL_FULL_SCALE)
    assert sat.roll == pytest.approx(0.01)  # the attitude filter's output is not the raw gyro


def test_a_frozen_camera_repeats_its_first_frame_and_depth_zero_keeps_colour():
    f = FaultInjector(3)
    f.start("camera_frozen", now=0.0, duration=1.0)
    first = f.rgbd(rgbd(10), 0.1)
    later = f.rgbd(rgbd(20), 0.5)
    assert (later.rgb == 10).all() and (later.depth == first.depth).all()
    assert (f.rgbd(rgbd(30), 1.0).rgb == 30).all()  # over: live frames again
    f.start("depth_zero", now=2.0, duration=1.0)
    blind = f.rgbd(rgbd(40), 2.5)
    assert (blind.depth == 0).all() and (blind.rgb == 40).all()


def test_clock_steps_accumulate_until_the_next_episode():
    f = FaultInjector(4)
    f.start("clock_back", now=5.0, duration=0.0)
    f.start("clock_back", now=6.0, duration=0.0, magnitude=0.5)
    assert f.clock_offset == pytest.approx(-2.5)
    f.clear()
    assert f.clock_offset == 0.0
    with pytest.raises(ValueError, match="cannot step back"):  # the clock never goes below 0
        f.start("clock_back", now=1.0, duration=0.0, magnitude=2.0)


@pytest.mark.parametrize("kind, duration, magnitude", [("meteor", 1.0, None), ("gnss_loss", math.nan, None),
                                                       ("gnss_loss", -1.0, None), ("gnss_jump", 1.0, math.inf)])
def test_bad_requests_are_refused(kind, duration, magnitude):
    with pytest.raises(ValueError):
        FaultInjector(0).start(kind, 0.0, duration, magnitude)
