"""The NMHE problem: the Gauss-Newton solver reaches ipopt's optimum; bounds and angle wrapping hold."""
import math

import numpy as np
import pytest

from common.robot_model import step_numpy, wrap_angle
from services.estimator.nmhe import SIDE_SLIP, NmheProblem, Window


def make_window(n, rng, mu=0.6, nu=0.8, dtheta=0.4, yaw0=0.3, gnss_sigma=0.05, drop=(), kappa=0.0, tilt=None):
    u = np.column_stack([np.full(n - 1, 1.0), 0.4 * np.sin(np.arange(n - 1) * 0.3)])
    tilt = np.zeros(n - 1) if tilt is None else tilt
    truth = np.empty((n, 3))
    truth[0] = (1.0, 2.0, yaw0)
    for k in range(n - 1):
        truth[k + 1] = step_numpy(truth[k], u[k], mu, nu, 0.1, -kappa * tilt[k])
    gnss_w = np.full((n, 2), 1 / gnss_sigma)
    gnss_w[list(drop)] = 0.0
    window = Window(
        gnss=truth[:, :2] + gnss_sigma * rng.standard_normal((n, 2)), gnss_sqrt_w=gnss_w,
        compass=wrap_angle(truth[:, 2] + dtheta + 0.02 * rng.standard_normal(n)), compass_sqrt_w=np.full(n, 50.0),
        controls=u, tilt=tilt, dt=np.full(n - 1, 0.1), x_prior=truth[0] + 0.02,
        m_prior=np.array([0.9, 0.9, dtheta + 0.05, 0.0]), sqrt_P_x=np.full(3, 10.0),
        sqrt_P_m=np.array([1.0, 1.0, 5.0, 0.5]), sqrt_P_q=np.tile([50.0, 50.0, 100.0], (n - 1, 1)))
    guess = np.column_stack([window.gnss, wrap_angle(window.compass - window.m_prior[2])])
    return window, truth, guess


@pytest.mark.parametrize("n", [10, 20])
@pytest.mark.parametrize("case", ["interior", "mu_at_upper_bound", "dropout", "side_slope"])
def test_gauss_newton_matches_ipopt(n, case):
    rng = np.random.default_rng(n)
    drop = range(2, n // 2) if case == "dropout" else ()
    # across the slope of a hill: roll rising from level to 8 degrees, sliding downhill at kappa 3
    slope = dict(kappa=3.0, tilt=np.sin(np.linspace(0.0, math.radians(8.0), n - 1))) if case == "side_slope" else {}
    window, truth, guess = make_window(n, rng, mu=1.0 if case == "mu_at_upper_bound" else 0.6, drop=drop, **slope)
    if case == "mu_at_upper_bound":  # the robot went further than commanded: unbounded, mu would be 1.15
        window.gnss = truth[0, :2] + 1.15 * (truth[:, :2] - truth[0, :2])
    problem = NmheProblem(n)
    w0 = problem.initial_guess(guess, [1.0, 1.0, window.m_prior[2], 0.0])
    gn = problem.solve(window, w0, "gn")
    ref = problem.solve(window, w0, "ipopt")
    assert gn.success and ref.success
    assert abs(gn.cost - ref.cost) <= 1e-6 * (1 + ref.cost)
    np.testing.assert_allclose(gn.m[:SIDE_SLIP], ref.m[:SIDE_SLIP], atol=1e-5)
    # on level ground kappa's optimum is its prior, 0, on its bound with a zero multiplier, which an interior
    # point only nears as the square root of its barrier parameter
    assert gn.m[SIDE_SLIP] == pytest.approx(ref.m[SIDE_SLIP], abs=1e-4)
    np.testing.assert_allclose(gn.states, ref.states, atol=1e-5)
    assert 0.0 <= gn.m[0] <= 1.0 and 0.0 <= gn.m[1] <= 1.0
    if case == "mu_at_upper_bound":
        assert gn.m[0] == pytest.approx(1.0, abs=1e-9)
    else:
        assert gn.m[0] == pytest.approx(0.6, abs=0.05)
    if slope:  # one window's fixes confound part of the slide with the offset; a drive tells them apart
        assert 1.0 < gn.m[SIDE_SLIP] < 4.0
    else:
        assert gn.m[SIDE_SLIP] == pytest.approx(0.0, abs=1e-9)
    assert gn.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(gn.covariance) > 0)


def test_angles_wrap_across_pi():
    """Heading and offset near +-pi: the wrapped residuals see no 2 pi jump, dtheta comes back in [-pi, pi)."""
    rng = np.random.default_rng(3)
    window, truth, guess = make_window(20, rng, dtheta=3.0, yaw0=3.0)  # compass = yaw + 3 crosses pi
    problem = NmheProblem(20)
    # a warm start on another branch of the angles: yaws and dtheta shifted by whole turns
    guess[:, 2] += 2 * math.pi
    sol = problem.solve(window, problem.initial_guess(guess, [1.0, 1.0, 3.0 - 2 * math.pi, 0.0]), "gn")
    assert sol.success
    assert -math.pi <= sol.m[2] < math.pi
    assert abs(wrap_angle(sol.m[2] - 3.0)) < 0.02
    assert np.abs(wrap_angle(sol.states[:, 2] - truth[:, 2])).max() < 0.03
    assert sol.m[0] == pytest.approx(0.6, abs=0.05)


def test_window_shape_is_checked():
    rng = np.random.default_rng(0)
    window, _, guess = make_window(10, rng)
    with pytest.raises(ValueError, match="shape"):
        NmheProblem(12).solve(window, np.zeros(39), "gn")
