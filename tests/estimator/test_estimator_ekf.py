"""The EKF alone: IMU-rate prediction (2.5-D) and delayed full-state corrections."""
import math

import numpy as np
import pytest

from services.estimator.ekf import OFFSET_ERROR, Ekf

Q = np.array([0.05**2, 0.05**2, 0.02**2, 0.5**2, 0.5**2, 1e-8])


def started(mu=0.5, yaw=0.0):
    ekf = Ekf(Q, history_s=2.0)
    ekf.reset(0.0, np.array([0.0, 0.0, yaw, mu, 1.0, 0.2]), np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4]))
    return ekf


def test_prediction_uses_mu_times_command_the_gyro_and_the_pitch():
    ekf = started(mu=0.5)
    pitch = 0.3  # driving uphill: the horizontal travel is cos(pitch) of the path
    for k in range(1, 101):
        ekf.predict(0.01 * k, np.array([0.0, 0.0, 0.2]), 0.0, pitch, 1.0)
    assert ekf.s[2] == pytest.approx(0.2 / math.cos(pitch), rel=1e-6)  # body gyro z tilted into world yaw rate
    dist = math.hypot(ekf.s[0], ekf.s[1])
    assert dist == pytest.approx(0.5 * math.cos(pitch), rel=0.01)
    assert ekf.v == pytest.approx(0.5)
    assert np.all(np.linalg.eigvalsh(ekf.P) > 0)
    assert ekf.P[0, 0] > 1e-4  # uncertainty grew


def test_on_a_side_slope_the_prediction_crabs_downhill_by_the_nmhes_side_slip():
    """Roll 0.1 rad (left side up, REP 103) with kappa 2: the course runs -0.2 rad off the heading, and the
    position's Jacobian is the same model's (a finite difference in yaw and mu)."""
    roll = math.asin(0.1)
    ekf = started(mu=0.5)
    ekf.side_slip = 2.0
    for k in range(1, 101):
        ekf.predict(0.01 * k, np.zeros(3), roll, 0.0, 1.0)
    assert math.atan2(ekf.s[1], ekf.s[0]) == pytest.approx(-0.2, abs=1e-6)
    assert math.hypot(ekf.s[0], ekf.s[1]) == pytest.approx(0.5, rel=1e-6)  # mu is the speed along the course
    assert ekf.s[2] == pytest.approx(0.0)
    for i, h in ((2, 1e-6), (3, 1e-6)):
        moved = []
        for sign in (1, -1):
            e = started(mu=0.5)
            e.side_slip, e.s[i] = 2.0, e.s[i] + sign * h
            e.predict(0.1, np.zeros(3), roll, 0.0, 1.0)
            moved.append(e.s[:2].copy())
        e = started(mu=0.5)
        e.side_slip = 2.0
        e.P = np.eye(6)
        e.predict(0.1, np.zeros(3), roll, 0.0, 1.0)
        F_col = (moved[0] - moved[1]) / (2 * h)
        # P = F F' + Q dt from P = I: column i of F is recovered from P's rows x and y against the others
        np.testing.assert_allclose(F_col, [e.P[0, i], e.P[1, i]], atol=1e-6)


def test_a_delayed_correction_is_measured_against_the_past_state():
    ekf = started(mu=1.0)
    for k in range(1, 51):
        ekf.predict(0.01 * k, np.zeros(3), 0.0, 0.0, 1.0)  # 0.5 m along x by t = 0.5
    # The NMHE says at t = 0.3 the robot was at x = 0.25, not 0.3: 5 cm behind; mu 0.8.
    z = np.array([0.25, 0.0, 0.0, 0.8, 1.0, 0.2])
    innovation = ekf.correct(0.3, z, np.diag([1e-6] * 6))
    assert innovation[0] == pytest.approx(-0.05, abs=1e-3)
    assert ekf.s[0] == pytest.approx(0.45, abs=0.01)  # the present state moved by the past error
    assert ekf.s[3] == pytest.approx(0.8, abs=0.01)


def test_corrections_wrap_angles_and_clip_traction():
    ekf = started(yaw=3.1)
    z = np.array([0.0, 0.0, -3.1, 1.3, -0.2, 0.2])  # yaw across pi; mu, nu beyond their bounds
    innovation = ekf.correct(0.0, z, np.diag([1e-6] * 6))
    assert innovation[2] == pytest.approx(2 * math.pi - 6.2, abs=1e-9)
    assert -math.pi <= ekf.s[2] < math.pi
    assert 0.0 <= ekf.s[3] <= 1.0 and 0.0 <= ekf.s[4] <= 1.0


def test_an_assumed_offset_withdrawn_moves_yaw_and_offset_together():
    """The filter followed an assumed compass offset (0.2, tightly). Once the NMHE learns it is 0.6, the
    assumption's uncertainty is given back: yaw and offset move to the NMHE's, their sum (the compass) stays."""
    ekf = started(yaw=0.5)
    z = np.array([0.0, 0.0, 0.1, 0.5, 1.0, 0.6])
    R = np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4])
    held = started(yaw=0.5)
    held.correct(0.0, z, R)
    assert held.s[5] == pytest.approx(0.4, abs=0.01)  # without: halfway, as if the assumption were a measurement
    ekf.widen(OFFSET_ERROR, 10.0)
    ekf.correct(0.0, z, R)
    assert ekf.s[2] == pytest.approx(0.1, abs=1e-3) and ekf.s[5] == pytest.approx(0.6, abs=1e-3)
    assert ekf.s[2] + ekf.s[5] == pytest.approx(0.7, abs=1e-3)
    assert np.all(np.linalg.eigvalsh(ekf.P) > 0)
