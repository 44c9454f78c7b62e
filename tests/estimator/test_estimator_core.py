"""The estimator core on synthetic data from common.robot_model with known traction steps and noise."""
import math

import numpy as np
import pytest

from common.robot_model import wrap_angle
from services.estimator.estimator import TractionEstimator
from services.estimator.nmhe import SIDE_SLIP, Solution
from services.estimator.settings import EstimatorSettings
from services.estimator.synthetic import Patch, drive

from estimator_helpers import column, run_core, steady_mask

PATCHES = [Patch(0.0, 0.9, 0.85, "grass"), Patch(10.0, 0.4, 0.5, "mud"), Patch(20.0, 0.65, 0.7, "snow")]


@pytest.fixture(scope="module")
def clean_run():
    streams = drive(30.0, PATCHES, dtheta=2.0, seed=1, gnss_sigma=0.05)
    return streams, run_core(streams)


def test_mu_nu_tracked_through_steps(clean_run):
    streams, (est, rows) = clean_run
    t = column(rows, "t")
    steady = steady_mask(t, [p.start_s for p in PATCHES], settle_s=1.5) & (t > 2.0)
    mu_err = np.abs(column(rows, "mu") - column(rows, "tmu"))[steady]
    nu_err = np.abs(column(rows, "nu") - column(rows, "tnu"))[steady]
    # noise-free traction with 5 cm GNSS: a 2 s window pins mu to a few hundredths
    assert np.median(mu_err) < 0.05, np.median(mu_err)
    assert np.percentile(mu_err, 95) < 0.1
    # nu is only seen while turning; the command turns most of the time
    assert np.median(nu_err) < 0.1, np.median(nu_err)
    assert est.counts["failed"] == 0 and est.counts["outlier"] == 0


def test_mu_settles_within_1_5_s_of_a_step(clean_run):
    _, (_, rows) = clean_run
    for start in (10.0, 20.0):
        t = column(rows, "t", start, start + 4.0)
        err = np.abs(column(rows, "mu", start, start + 4.0) - column(rows, "tmu", start, start + 4.0))
        late = t >= start + 1.6  # 1.5 s plus one GNSS period for the fix that shows it
        assert np.all(err[late] < 0.1), (start, err[late].max())
        assert err[0] > 0.2  # the step was really there to settle from


def test_a_traction_change_is_detected_at_each_step_and_seldom_elsewhere(clean_run):
    _, (est, rows) = clean_run
    t, changing = column(rows, "t"), column(rows, "changing")
    for start in (10.0, 20.0):
        assert changing[(t >= start) & (t < start + 1.0)].any(), start
    steady = steady_mask(t, [p.start_s for p in PATCHES], settle_s=2.5) & (t > 2.0)
    assert changing[steady].mean() < 0.15, changing[steady].mean()  # 0.08: a few noise alarms of 0.5 s


def test_an_early_wrong_compass_offset_does_not_stick():
    """The first windows see the compass 0.2 rad off (say, a magnetic disturbance at the start). The
    arrival prior takes only what departing fixes contribute, so later windows overrule it; a prior
    that took each window's whole posterior would count every fix twenty times and hold the error."""
    streams = drive(20.0, PATCHES[:1], dtheta=0.5, seed=3, gnss_sigma=0.05)
    streams.imu = [(t, g, r, p, float(wrap_angle(c + (0.2 if t < 3.0 else 0.0)))) for t, g, r, p, c in streams.imu]
    _, rows = run_core(streams)
    late = np.abs(wrap_angle(column(rows, "dtheta", 12.0) - streams.dtheta))
    assert late.max() < 0.045, late.max()  # a prior counting each fix 20 times: 0.061


def test_compass_offset_recovered_and_pose_accurate(clean_run):
    streams, (est, rows) = clean_run
    dtheta = column(rows, "dtheta", 10.0)
    assert np.abs(wrap_angle(dtheta - streams.dtheta)).max() < 0.05
    ex = column(rows, "x", 3.0) - column(rows, "tx", 3.0)
    ey = column(rows, "y", 3.0) - column(rows, "ty", 3.0)
    assert math.sqrt(np.mean(ex**2 + ey**2)) < 1.5 * streams.gnss_sigma
    yaw_err = wrap_angle(column(rows, "yaw", 3.0) - column(rows, "tyaw", 3.0))
    assert np.sqrt(np.mean(yaw_err**2)) < 0.05
    assert set(column(rows, "status", 3.0)) == {"ok"}
    assert est.snapshot(30.0).detail["compass_offset_observed"] is True
    for cov in column(rows, "cov", 3.0)[::50]:
        assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_gnss_dropout_skips_then_recovers():
    streams = drive(24.0, PATCHES, dtheta=0.3, seed=2)
    est, rows = run_core(streams, gnss_filter=lambda t, xy: None if 11.0 <= t < 14.0 else xy)
    t = column(rows, "t")
    status = column(rows, "status")
    assert "degraded" in set(status[(t > 13.2) & (t < 14.0)])  # no fix for > 2 s
    assert est.counts["waiting"] >= 1  # the first fixes after the gap do not fill a window
    mu = column(rows, "mu")
    assert np.isfinite(mu).all()
    back = (t > 16.0) & (t < 20.0)  # two seconds after the gap the window is full of fixes again
    assert np.median(np.abs(mu[back] - column(rows, "tmu")[back])) < 0.05
    assert set(status[back]) == {"ok"}


def test_gnss_outliers_are_gated():
    streams = drive(20.0, PATCHES[:2], dtheta=0.3, seed=3)
    spikes = {round(s * 10) for s in (6.0, 6.5, 7.3, 12.1, 15.0)}
    est, rows = run_core(streams, gnss_filter=lambda t, xy: xy + 8.0 if round(t * 10) in spikes else xy)
    assert est.counts["outlier"] == len(spikes)
    ex = column(rows, "x", 3.0) - column(rows, "tx", 3.0)
    ey = column(rows, "y", 3.0) - column(rows, "ty", 3.0)
    assert np.hypot(ex, ey).max() < 0.3
    t = column(rows, "t")
    steady = steady_mask(t, [10.0], 1.5) & (t > 3.0)
    assert np.median(np.abs(column(rows, "mu") - column(rows, "tmu"))[steady]) < 0.05


def test_a_datum_jump_restarts_the_window():
    """Fixes that stay far away are the truth, not outliers: after max_consecutive the estimator restarts."""
    streams = drive(20.0, PATCHES[:1], dtheta=0.3, seed=4)
    settings = EstimatorSettings()
    est, rows = run_core(streams, settings, gnss_filter=lambda t, xy: xy + 20.0 if t >= 8.0 else xy)
    assert est.counts["outlier"] == settings.gate.max_consecutive
    ex = column(rows, "x", 14.0) - (column(rows, "tx", 14.0) + 20.0)
    assert np.abs(ex).max() < 0.3
    # the 20 m jump is not a traction change: the restarted window does not take the short memory
    assert not column(rows, "changing", 8.0, 10.0).any()
    # the compass offset is the mounting's: the restart holds the one learned, not the prior's 0
    assert np.abs(column(rows, "dtheta", 8.0) - 0.3).max() < 0.05


def test_solver_failure_keeps_the_last_estimate():
    streams = drive(8.0, PATCHES[:1], dtheta=0.3, seed=5)
    est = TractionEstimator(EstimatorSettings())
    problem = est.horizon.problem
    real_solve = problem.solve
    failing = {"on": False}

    def solve(window, w0, solver="gn"):
        sol = real_solve(window, w0, solver)
        if failing["on"]:  # a solver that gave up: garbage iterate, success False
            return Solution(states=np.full_like(sol.states, np.nan), m=np.full(3, np.nan), cost=math.inf,
                            iterations=sol.iterations, success=False, solve_ms=sol.solve_ms,
                            covariance=np.full((6, 6), np.nan), marginal_var=sol.marginal_var)
        return sol

    problem.solve = solve
    before = None
    for t, kind, e in streams.events():
        if kind == "cmd":
            est.add_command(t, e[1], e[2])
        elif kind == "imu":
            est.add_imu(t, e[1], e[2], e[3], e[4])
        else:
            if t >= 5.0 and not failing["on"]:
                failing["on"] = True
                before = est.horizon.estimate
            est.add_gnss(t, np.r_[e[1], 0.0], np.eye(3) * e[2])
    snap = est.snapshot(8.0)
    assert est.counts["failed"] > 0
    assert est.horizon.estimate is before  # held, not overwritten by the failed iterate
    assert snap.status == "degraded" and "nmhe" in snap.detail
    assert np.isfinite([snap.x, snap.y, snap.yaw, snap.mu, snap.nu]).all()


def test_duplicate_out_of_order_and_future_inputs_are_rejected():
    est = TractionEstimator(EstimatorSettings())
    assert est.add_command(1.0, 0.5, 0.0, seq=1, now=1.0) is None
    assert est.add_command(1.0, 0.7, 0.0, seq=2, now=1.0) is None  # a newer command within the same tick
    assert "duplicate" in est.add_command(1.0, 0.7, 0.0, seq=2, now=1.0)
    assert "duplicate" in est.add_command(1.1, 0.5, 0.0, seq=2, now=1.1)
    assert "out of order" in est.add_command(0.9, 0.5, 0.0, seq=3, now=1.1)
    unsequenced = TractionEstimator(EstimatorSettings())
    assert unsequenced.add_command(1.0, 0.5, 0.0, now=1.0) is None
    assert "duplicate" in unsequenced.add_command(1.0, 0.5, 0.0, now=1.0)
    assert "ahead" in est.add_command(10.0, 0.5, 0.0, seq=4, now=1.1)
    g = np.eye(3) * 0.01
    assert est.add_gnss(1.0, np.zeros(3), g, seq=1, now=1.0)[0] is None
    assert "out of order" in est.add_gnss(0.5, np.zeros(3), g, seq=2, now=1.0)[0]
    assert est.add_gnss(1.1, np.zeros(3), g, fix_quality=0, seq=3, now=1.1)[0] == "no fix"
    assert "positive" in est.add_gnss(1.2, np.zeros(3), -g, seq=4, now=1.2)[0]
    assert "out of range" in est.add_imu(1.0, np.zeros(3), 4.0, 0.0, 0.0, seq=1, now=1.0)
    assert est.snapshot(1.2).status == "initializing"


def test_a_clock_reset_restarts_the_estimate():
    """A sim episode reset sends time back: the estimator starts over rather than rejecting every input."""
    est = TractionEstimator(EstimatorSettings())
    first = drive(5.0, PATCHES[:1], dtheta=0.3, seed=6)
    second = drive(5.0, [Patch(0.0, 0.5, 0.6)], dtheta=0.3, seed=7, start=(10.0, -5.0, 1.0))
    for streams in (first, second):
        for t, kind, e in streams.events():
            if kind == "cmd":
                assert est.add_command(t, e[1], e[2], now=t) is None
            elif kind == "imu":
                assert est.add_imu(t, e[1], e[2], e[3], e[4], now=t) is None
            else:
                assert est.add_gnss(t, np.r_[e[1], 0.0], np.eye(3) * e[2], now=t)[0] is None
    assert est.time_resets == 1
    snap = est.snapshot(5.0)
    truth = second.truth_at(5.0)[0]
    assert math.hypot(snap.x - truth[0], snap.y - truth[1]) < 0.2
    assert snap.mu == pytest.approx(0.5, abs=0.1) and snap.status == "ok"


def test_fixes_can_be_added_without_solving_when_behind():
    """The node adds a backlog of fixes with solve=False and solves once for the newest."""
    streams = drive(6.0, PATCHES[:1], dtheta=0.3, seed=8)
    est = TractionEstimator(EstimatorSettings())
    kinds = []
    for i, (t, kind, e) in enumerate(streams.events()):
        if kind == "cmd":
            est.add_command(t, e[1], e[2])
        elif kind == "imu":
            est.add_imu(t, e[1], e[2], e[3], e[4])
        else:
            behind = 3.0 <= t < 4.0 and round(t * 10) % 5 != 0  # solve only every 5th fix in this second
            kinds.append(est.add_gnss(t, np.r_[e[1], 0.0], np.eye(3) * e[2], solve=not behind)[1].kind)
    assert kinds.count("deferred") == 8
    assert est.counts["deferred"] == 8 and est.counts["failed"] == 0
    truth, mu, _ = streams.truth_at(6.0)
    snap = est.snapshot(6.0)
    assert math.hypot(snap.x - truth[0], snap.y - truth[1]) < 0.15
    assert snap.mu == pytest.approx(mu, abs=0.1)


def test_a_nudge_back_and_forth_does_not_set_the_heading():
    """As a robot starting a turn: commands back, then forward, netting a little reverse, while the robot
    creeps 15 cm forward. That track says nothing about the heading, yet the fitted yaw comes out off by
    about pi (in the field rig, mu then went to 0 and the robot stalled at its start)."""
    def truth(t):
        return (0.05, 0.0) if 1.0 <= t < 4.0 else (0.0, 0.0)

    def told(t):
        return (-0.1, 0.0) if 1.0 <= t < 2.6 else (0.1, 0.0) if 2.6 <= t < 4.0 else (0.0, 0.0)

    streams = drive(6.0, PATCHES[:1], dtheta=0.2, seed=5, gnss_sigma=0.01, command=truth)
    streams.cmd = [(t, *told(t)) for t, _, _ in streams.cmd]
    _, rows = run_core(streams)
    err = np.abs(wrap_angle(column(rows, "yaw", 1.5) - column(rows, "tyaw", 1.5)))
    assert err.max() < 0.5, err.max()  # the compass and the offset's prior (0 for 0.2): about 0.2


def test_after_a_turn_in_place_with_a_little_reverse_the_drive_ahead_shows_the_heading():
    """The field rig's start: MPPI turns in place with a little reverse (the robot slips a few cm
    forward instead), then drives ahead. The offset waits for the drive ahead, then is learned; mu
    stays the ground's, so the robot is not believed stuck."""
    def truth(t):
        return (0.03, 1.5) if 1.0 <= t < 2.5 else (0.8, 0.0) if t >= 2.5 else (0.0, 0.0)

    def told(t):
        return (-0.15, 1.5) if 1.0 <= t < 2.5 else (0.8, 0.0) if t >= 2.5 else (0.0, 0.0)

    streams = drive(8.0, PATCHES[:1], dtheta=0.6, seed=7, gnss_sigma=0.02, command=truth)
    streams.cmd = [(t, *told(t)) for t, _, _ in streams.cmd]
    est, rows = run_core(streams)
    err = np.abs(wrap_angle(column(rows, "yaw", 1.0) - column(rows, "tyaw", 1.0)))
    assert err.max() < 0.8, err.max()  # held at the prior (0 for 0.6) until the drive ahead
    assert np.abs(wrap_angle(column(rows, "dtheta", 6.5) - 0.6)).max() < 0.05
    assert err[column(rows, "t", 1.0) >= 6.5].max() < 0.05
    assert column(rows, "mu", 6.5).min() > 0.7  # the ground's 0.9
    assert rows[-1]["status"] == "ok" and est.horizon.dtheta_sigma < 0.1


def test_mu_goes_to_zero_while_the_wheels_spin_in_place_and_recovers_once_the_robot_moves():
    """Entrapment (sunk, high-centred): the commands go on, the robot stays where it is (mu = nu = 0 from
    15 to 25 s); the estimate says so within 1.5 s, keeps the position, and has the ground's traction back
    within 2 s of the robot moving again."""
    streams = drive(40.0, [Patch(0.0, 0.8, 0.8, "firm"), Patch(15.0, 0.0, 0.0, "entrapped"),
                           Patch(25.0, 0.8, 0.8, "firm")], dtheta=0.4, seed=2)
    _, rows = run_core(streams)
    trapped = [r for r in rows if 16.5 <= r["t"] < 25.0]
    assert max(r["mu"] for r in trapped) < 0.1 and max(r["nu"] for r in trapped) < 0.1
    assert max(math.hypot(r["x"] - r["tx"], r["y"] - r["ty"]) for r in trapped) < 0.2
    moving = [r for r in rows if 27.0 <= r["t"]]
    assert max(abs(r["mu"] - 0.8) for r in moving) < 0.15 and max(abs(r["nu"] - 0.8) for r in moving) < 0.2


def test_on_side_slopes_the_side_slip_keeps_the_compass_offset_the_mountings():
    """Weaving across hills (roll +-0.12 rad) from grass onto mud and snow that slide downhill as the robot
    drives (crab = -kappa sin(roll), kappa 3 and 2.5). The NMHE learns each ground's kappa and the offset
    stays within 0.08 (0.061 measured); the paper's model, with no side slip, puts the slide into the
    offset (0.131)."""
    slopes = [Patch(0.0, 0.9, 0.85, "grass", side_slip=0.1), Patch(12.0, 0.4, 0.5, "mud", side_slip=3.0),
              Patch(28.0, 0.65, 0.7, "snow", side_slip=2.5)]
    streams = drive(40.0, slopes, dtheta=0.5, seed=4, gnss_sigma=0.05,
                    attitude=lambda t: (0.12 * math.sin(0.3 * t), 0.02 * math.sin(1.3 * t)))
    est = TractionEstimator(EstimatorSettings())
    kappa, offset_err = [], []
    for t, kind, e in streams.events():
        if kind == "cmd":
            est.add_command(t, e[1], e[2])
        elif kind == "imu":
            est.add_imu(t, e[1], e[2], e[3], e[4])
            if t > 5.0:
                offset_err.append(abs(float(wrap_angle(est.snapshot(t).compass_offset - streams.dtheta))))
        else:
            _, update = est.add_gnss(t, np.r_[e[1], 0.0], np.eye(3) * e[2])
            if update.kind == "solved":
                kappa.append((t, update.estimate.m[SIDE_SLIP]))
    kappa = np.array(kappa)
    assert max(offset_err) < 0.08, max(offset_err)
    assert est.snapshot(40.0).detail["side_slip"] == pytest.approx(kappa[-1, 1], abs=1e-3)  # the operator sees it
    on_mud = kappa[(kappa[:, 0] > 16.0) & (kappa[:, 0] < 28.0), 1]
    on_snow = kappa[kappa[:, 0] > 32.0, 1]
    assert np.median(on_mud) == pytest.approx(3.0, abs=0.5) and np.median(on_snow) == pytest.approx(2.5, abs=0.5)
    _, rows = run_core(streams, EstimatorSettings(nmhe={"max_side_slip": 1e-9}))
    assert np.abs(wrap_angle(column(rows, "dtheta", 5.0) - streams.dtheta)).max() > 0.1
