"""The estimator on a field robot's real commanded and measured twist (shared/data/real/wvn_twist).

The measured body twist (vx, vy, wz at ~400 Hz) is dead-reckoned into a trajectory; that trajectory
is sampled as 10 Hz GNSS with 3 cm noise and as a 100 Hz compass (offset 1 rad, 0.02 rad noise)
and gyro; the commanded twist (vx, wz at 20 Hz) is the estimator's input, as on the robot.

Reference: the measured-over-commanded speed ratio, taken as the ratio of the mean measured and
mean commanded forward speeds over the NMHE's own window (the last 2 s, older samples weighted down
by the estimator's steady-ground forgetting factor, as it weighs its nodes while no traction change
is detected), clipped to [0, 1] like mu. That is the quantity the window can see: the estimator fits
one mu to the distance travelled over the window, so a sample-by-sample ratio (which swings with the
legged robot's gait) is not a fair target. Compared only where the commanded speed exceeds 0.2 m/s
both now and on average over the window (stops and starts have no defined ratio).

Tolerance: median <= 0.06 and 90th percentile <= 0.12 (measured: median 0.033, p90 0.083).
Justification: on steady ground the NMHE weighs its nodes down by 0.85 per node
(settings.nmhe.steady_forgetting), so its effective memory is (1 + 0.85) / (1 - 0.85) ~ 12 fixes
~ 1.2 s. Over that baseline the commanded travel is ~1 m, and 3 cm GNSS noise alone gives mu a
standard deviation of ~0.03 (median |error| ~ 0.67 sigma ~ 0.02). The legged robot's lateral
velocity, which the skid-steer model cannot represent (vy up to 0.18 m/s, ~20 % of vx), and its
gait-frequency speed oscillation add about a hundredth; near the fast ratio changes (0.8 -> 0.2
within ~2 s around t = 11-13 s) the estimator switches to its short memory, which the reference
does not follow, hence the p90.
"""
import numpy as np

from common.robot_model import wrap_angle
from services.estimator.estimator import TractionEstimator
from services.estimator.settings import EstimatorSettings


MEDIAN_TOL, P90_TOL = 0.06, 0.12


def load(path):
    a = np.loadtxt(path, delimiter=",", comments="#")
    return a[:, 0] + a[:, 1] * 1e-9, a[:, 2:]


def dead_reckon(t, twist):
    """Integrate the body twist (vx, vy, wz) into world (x, y, yaw)."""
    traj = np.zeros((len(t), 3))
    for k in range(1, len(t)):
        dt = t[k] - t[k - 1]
        vx, vy, wz = twist[k - 1, 0], twist[k - 1, 1], twist[k - 1, 5]
        c, s = np.cos(traj[k - 1, 2]), np.sin(traj[k - 1, 2])
        traj[k] = traj[k - 1] + dt * np.array([vx * c - vy * s, vx * s + vy * c, wz])
    return traj


def window_mean(t, v, now, forgetting_per_s):
    """Mean of v over the window, older samples weighted down as the NMHE weighs its nodes."""
    w = forgetting_per_s ** (now - t)
    return float(np.sum(w * v) / np.sum(w)) if len(t) else 0.0


def test_mu_follows_measured_over_commanded_speed(shared_dir):
    data = shared_dir / "data" / "real" / "wvn_twist"
    tc, cmd = load(data / "commanded_twist.csv")
    tm, meas = load(data / "measured_twist.csv")
    t0 = min(tc[0], tm[0])
    tc, tm = tc - t0, tm - t0
    traj = dead_reckon(tm, meas)
    rng = np.random.default_rng(0)
    gnss_sigma, offset, window_s = 0.03, 1.0, 2.0
    settings = EstimatorSettings()
    assert settings.nmhe.nodes / settings.nmhe.rate_hz == window_s
    forgetting_per_s = settings.nmhe.steady_forgetting ** settings.nmhe.rate_hz
    est = TractionEstimator(settings)
    estimated, reference = [], []
    for tick in range(int(tm[-1] * 100)):
        t = tick / 100.0
        k = min(int(np.searchsorted(tm, t)), len(tm) - 1)
        j = max(int(np.searchsorted(tc, t, side="right")) - 1, 0)
        if tick % 5 == 0:  # 20 Hz command
            assert est.add_command(t, cmd[j, 0], cmd[j, 5]) is None
        gyro = np.array([0.0, 0.0, meas[k, 5] + 0.005 * rng.standard_normal()])
        compass = float(wrap_angle(traj[k, 2] + offset + 0.02 * rng.standard_normal()))
        assert est.add_imu(t, gyro, 0.0, 0.0, compass) is None
        if tick % 10:
            continue
        fix = np.r_[traj[k, :2] + gnss_sigma * rng.standard_normal(2), 0.0]
        reason, update = est.add_gnss(t, fix, np.eye(3) * gnss_sigma**2)
        assert reason is None
        in_window_c = (tc > t - window_s) & (tc <= t)
        in_window_m = (tm > t - window_s) & (tm <= t)
        v_cmd = window_mean(tc[in_window_c], cmd[in_window_c, 0], t, forgetting_per_s)
        if update.kind != "solved" or abs(cmd[j, 0]) <= 0.2 or abs(v_cmd) <= 0.2:
            continue
        estimated.append(update.estimate.m[0])
        v_meas = window_mean(tm[in_window_m], meas[in_window_m, 0], t, forgetting_per_s)
        reference.append(np.clip(v_meas / v_cmd, 0.0, 1.0))
    estimated, reference = np.array(estimated), np.array(reference)
    assert len(estimated) > 250  # ~34 s of driving above 0.2 m/s
    assert reference.max() > 0.7 and reference.min() < 0.1  # the data really spans slipping and driving
    err = np.abs(estimated - reference)
    figures = f"median {np.median(err):.3f}, p90 {np.percentile(err, 90):.3f}"
    assert np.median(err) <= MEDIAN_TOL, figures
    assert np.percentile(err, 90) <= P90_TOL, figures
    print(f"mu vs measured/commanded speed ratio: {figures}")
    assert est.counts["failed"] == 0
