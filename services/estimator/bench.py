"""`wayfast bench estimator`: NMHE solve times (ipopt and Gauss-Newton on the same windows) and accuracy.

Solve times: the estimator runs over a synthetic drive with the Gauss-Newton solver, as in
operation (warm starts, sliding priors); every window it solves is solved again by ipopt from the
same warm start, so both solvers see identical problems and their answers are compared.
Accuracy on synthetic data runs the estimator core over grass / snow / mud patches of
common.robot_model; the sim accuracy run (services/estimator/sim_accuracy.py) drives the MuJoCo sim.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import median_filter

from common.config import load_settings
from common.robot_model import wrap_angle
from services.estimator.estimator import TractionEstimator
from services.estimator.horizon import MovingHorizon
from services.estimator.settings import EstimatorSettings
from services.estimator.synthetic import Patch, drive

# mu of the sim's classes (services/sim/terrain.py NOMINAL_MU; nu chosen lower on soft ground)
SYNTHETIC_PATCHES = [Patch(0.0, 0.97, 0.9, "grass"), Patch(10.0, 0.3, 0.5, "snow"), Patch(20.0, 0.97, 0.9, "grass"),
                     Patch(30.0, 0.25, 0.45, "mud"), Patch(40.0, 0.97, 0.9, "grass")]
SETTLE_TOL = 0.1
# The error is median-filtered over this span before the tolerance test: a single noisy fix (the estimate
# is held 0.1 s between fixes) is noise on settled ground, not a lack of settling; two in a row count.
SETTLE_SPIKE_S = 0.3
SETTLE_LIMIT_S = 1.5
NEXT_CHANGE_MARGIN_S = 1.0


@dataclass
class SolveTimes:
    nodes: int
    gn_ms: np.ndarray  # wall time
    ipopt_ms: np.ndarray
    gn_cpu_ms: np.ndarray  # this thread's CPU time: what the solve costs, without other processes' preemption
    ipopt_cpu_ms: np.ndarray
    max_m_diff: float
    max_state_diff: float


def solve_times(nodes: int, duration_s: float = 20.0, settings: EstimatorSettings | None = None,
                progress=None) -> SolveTimes:
    settings = (settings or EstimatorSettings()).model_copy(deep=True)
    settings.nmhe.nodes, settings.nmhe.solver = nodes, "gn"
    streams = drive(duration_s, SYNTHETIC_PATCHES, dtheta=0.2, seed=nodes, gnss_sigma=0.02)
    horizon = MovingHorizon(settings.nmhe, settings.gate, settings.cmd_timeout_s)
    problem = horizon.problem
    gn_solve = problem.solve
    gn_ms, ipopt_ms, gn_cpu, ipopt_cpu, m_diff, x_diff = [], [], [], [], [0.0], [0.0]

    def timed(solver, window, w0, wall, cpu):
        t0, c0 = time.perf_counter(), time.thread_time()
        sol = gn_solve(window, w0, solver)
        cpu.append(1e3 * (time.thread_time() - c0))
        wall.append(1e3 * (time.perf_counter() - t0))
        return sol

    def timed_solve(window, w0, solver="gn"):
        gn = timed("gn", window, w0, gn_ms, gn_cpu)
        ref = timed("ipopt", window, w0, ipopt_ms, ipopt_cpu)
        if gn.success and ref.success:
            m_diff.append(float(np.max(np.abs(np.r_[gn.m[:2] - ref.m[:2], wrap_angle(gn.m[2] - ref.m[2])]))))
            x_diff.append(float(np.max(np.abs(gn.states[:, :2] - ref.states[:, :2]))))
        if progress is not None:
            progress.update(1)
        return gn

    problem.solve = timed_solve
    for t, kind, e in streams.events():
        if kind == "cmd":
            horizon.add_command(t, e[1], e[2])
        elif kind == "imu":
            horizon.add_imu(t, e[4], e[2])
        else:
            horizon.add_gnss(t, e[1], np.array([e[2], e[2]]))
    return SolveTimes(nodes, np.array(gn_ms), np.array(ipopt_ms), np.array(gn_cpu), np.array(ipopt_cpu),
                      max(m_diff), max(x_diff))


def settle_times(t: np.ndarray, mu: np.ndarray, truth_mu: np.ndarray, changes: list[float],
                 horizon_s: float = 5.0, spike_s: float = SETTLE_SPIKE_S) -> list[float]:
    """Per change: seconds after it until |mu - truth|, median-filtered over spike_s, stays below
    SETTLE_TOL (until shortly before the next change, at most horizon_s later)."""
    err = np.abs(mu - truth_mu)
    if spike_s > 0 and len(t) > 1:
        err = median_filter(err, size=max(1, int(round(spike_s / float(np.median(np.diff(t)))))) | 1, mode="nearest")
    out = []
    for i, start in enumerate(changes):
        # the wheels meet the next patch before the robot's centre (the terrain label) does
        end = min(start + horizon_s, changes[i + 1] - NEXT_CHANGE_MARGIN_S if i + 1 < len(changes) else math.inf)
        sel = (t >= start) & (t < end)
        if not sel.any():
            continue
        bad = np.nonzero(err[sel] >= SETTLE_TOL)[0]
        out.append(0.0 if len(bad) == 0 else float(t[sel][bad[-1]] - start) + (t[1] - t[0]))
    return out


@dataclass
class Run:
    """Time series of one drive: estimated and true mu, compass offset and position errors."""

    t: np.ndarray
    mu: np.ndarray
    truth_mu: np.ndarray
    dtheta_err: np.ndarray
    pos_err: np.ndarray
    changes: list[float]  # times the robot entered another patch
    drive_start: float = 0.0


def accuracy_figures(runs: list[Run]) -> dict:
    """The bench's accuracy figures, pooled over runs."""
    steady_err, settle, strict, dtheta, pos = [], [], [], [], []
    for run in runs:
        t = np.asarray(run.t)
        err = np.abs(np.asarray(run.mu) - np.asarray(run.truth_mu))
        steady = t > run.drive_start + 2.0
        for start in run.changes:
            steady &= ~((t >= start) & (t < start + SETTLE_LIMIT_S))
        steady_err.append(err[steady])
        settle += settle_times(t, np.asarray(run.mu), np.asarray(run.truth_mu), run.changes)
        strict += settle_times(t, np.asarray(run.mu), np.asarray(run.truth_mu), run.changes, spike_s=0.0)
        dtheta.append(np.abs(np.asarray(run.dtheta_err))[t > run.drive_start + 10.0])
        pos.append(np.asarray(run.pos_err)[t > run.drive_start + 3.0])
    steady_err, dtheta, pos = np.concatenate(steady_err), np.concatenate(dtheta), np.concatenate(pos)
    return {
        "mu_abs_err_p50": float(np.median(steady_err)),
        "mu_abs_err_p90": float(np.percentile(steady_err, 90)),
        "settle_s": float(max(settle)) if settle else math.nan,
        "settle_s_each": [round(float(x), 2) for x in settle],
        "settle_s_strict": float(max(strict)) if strict else math.nan,  # no filter: every fix within the tolerance
        "dtheta_abs_err": float(np.median(dtheta)),
        "dtheta_abs_err_max": float(np.max(dtheta)),
        "pos_rmse_m": float(np.sqrt(np.mean(pos**2))),
    }


def synthetic_accuracy(settings: EstimatorSettings | None = None, gnss_sigma: float = 0.02, seed: int = 0) -> dict:
    streams = drive(50.0, SYNTHETIC_PATCHES, dtheta=0.2, seed=seed, gnss_sigma=gnss_sigma, compass_sigma=0.01,
                    gyro_sigma=0.005)
    est = TractionEstimator(settings or EstimatorSettings())
    rows = []
    for t, kind, e in streams.events():
        if kind == "cmd":
            est.add_command(t, e[1], e[2])
        elif kind == "imu":
            est.add_imu(t, e[1], e[2], e[3], e[4])
            if round(t * 100) % 2 == 0:
                s = est.snapshot(t)
                truth, mu, _ = streams.truth_at(t)
                rows.append((t, s.mu, mu, wrap_angle(s.compass_offset - streams.dtheta), math.hypot(s.x - truth[0], s.y - truth[1])))
        else:
            est.add_gnss(t, np.r_[e[1], 0.0], np.eye(3) * e[2])
    r = np.array(rows)
    figures = accuracy_figures([Run(r[:, 0], r[:, 1], r[:, 2], r[:, 3], r[:, 4],
                                    [p.start_s for p in SYNTHETIC_PATCHES[1:]])])
    figures.update(source="synthetic (common.robot_model)", gnss_sigma=gnss_sigma)
    return figures


def load_estimator_settings(profile=None, overrides=None) -> EstimatorSettings:
    return load_settings(EstimatorSettings, "estimator", profile, overrides)
