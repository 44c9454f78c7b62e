"""The moving window around the NMHE: nodes from GNSS fixes, priors, warm starts, gates and dropouts.

A node is one GNSS epoch. A gap in the fixes longer than 1.5 nominal periods is filled with
nodes without a fix (weight 0) at the nominal rate, so every model step stays short; a window
with fewer than `min_fixes` fixes is not solved (the estimate is kept and ages). While the
window fills, the problem's first nodes are padding (no measurements, zero command), so one
problem of N nodes serves every window length. When the window slides, the solution at the new
first node and the solved m become the arrival priors. The state's is weighted by the smaller of
P_x and the solution's own information; m's by the smaller of P_m and the information the fixes
that have left the window contributed (so a compass offset that was not yet observable stays
loosely held, and no fix is counted twice). Nodes weigh less with age, fast across a traction
change that a CUSUM on the fixes detects, slowly otherwise. Fixes far from the prediction are
gated out; a run of them restarts.

The compass offset dtheta is held at its prior until the track has shown the heading
(OneWayTrack): a robot nudged back and forth while it turns, or creeping against its commands
as it slips, moves centimetres that the model explains as well with the heading turned by pi
and mu near 0; left free, dtheta followed them there and a robot that believed it could not
move never drove. The side slip kappa is held at its prior with it: free, it took up the
held offset's error as a slide. While held, the offset is assumed (the EKF follows it) but
counted unknown (status, gates, arrival weights).
"""
from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Literal, Optional

import numpy as np

from common.robot_model import step_numpy, wrap_angle
from services.estimator.nmhe import DTHETA, MU, NU, SIDE_SLIP, NmheProblem, Solution, Window
from services.estimator.settings import GateSettings, NmheSettings


class CommandHistory:
    """Commanded (v, omega), held from each stamp until the next one or until it times out."""

    def __init__(self, timeout_s: float, keep_s: float):
        self.timeout_s, self.keep_s = timeout_s, keep_s
        self._t: list[float] = []
        self._u: list[tuple[float, float]] = []

    def add(self, t: float, v: float, omega: float) -> None:
        self._t.append(t)
        self._u.append((v, omega))
        while self._t and self._t[0] < t - self.keep_s and len(self._t) > 1:
            self._t.pop(0)
            self._u.pop(0)

    def at(self, t: float) -> np.ndarray:
        i = bisect.bisect_right(self._t, t) - 1
        if i < 0 or t - self._t[i] > self.timeout_s:
            return np.zeros(2)
        return np.array(self._u[i])

    def average(self, t0: float, t1: float) -> np.ndarray:
        """Time average of the held command over [t0, t1]."""
        if t1 <= t0:
            return self.at(t1)
        cuts = [t0] + [t for t in self._t if t0 < t < t1] + [t1]
        total = np.zeros(2)
        for a, b in zip(cuts[:-1], cuts[1:]):
            i = bisect.bisect_right(self._t, a) - 1
            if i < 0:
                continue
            held_until = min(b, self._t[i] + self.timeout_s)
            if held_until > a:
                total += (held_until - a) * np.array(self._u[i])
        return total / (t1 - t0)


class AngleHistory:
    """Angle readings (compass yaw, roll); the reading at a time is interpolated (on the circle) between
    neighbours."""

    def __init__(self, max_gap_s: float, keep_s: float):
        self.max_gap_s, self.keep_s = max_gap_s, keep_s
        self._t: deque[float] = deque()
        self._yaw: deque[float] = deque()

    def add(self, t: float, yaw: float) -> None:
        self._t.append(t)
        self._yaw.append(yaw)
        while self._t and self._t[0] < t - self.keep_s:
            self._t.popleft()
            self._yaw.popleft()

    def at(self, t: float) -> Optional[float]:
        ts = self._t
        if not ts:
            return None
        i = bisect.bisect_left(ts, t)
        if i < len(ts) and ts[i] == t:
            return self._yaw[i]
        if 0 < i < len(ts):
            t0, t1 = ts[i - 1], ts[i]
            if t1 - t0 > 2 * self.max_gap_s:
                return None
            a0, a1 = self._yaw[i - 1], self._yaw[i]
            return float(wrap_angle(a0 + (t - t0) / (t1 - t0) * wrap_angle(a1 - a0)))
        j = 0 if i == 0 else len(ts) - 1
        return self._yaw[j] if abs(ts[j] - t) <= self.max_gap_s else None


class OneWayTrack:
    """Whether the robot has gone the way it was told far enough for the track to show its heading.

    A run is the commands since |v| last reached min_speed with the other sign (standing between
    them does not end it). From the last fix before the run, the fixes must get `sigmas` fix sigmas
    away, no further than the run commanded (a robot pushed or sliding does not show where it
    points), and the window must hold no command of the other sign, so none that decides the
    offset mixes the two ways."""

    def __init__(self, sigmas: float, min_speed: float):
        self.sigmas, self.min_speed = sigmas, min_speed
        self.shown = False
        self._sign = 0.0
        self._reversed_at = -math.inf
        self._last_fix: Optional[np.ndarray] = None
        self._anchor: Optional[np.ndarray] = None
        self._commanded = 0.0

    def add(self, t: float, dt: float, v: float, gnss: Optional[np.ndarray], gnss_var: np.ndarray,
            window_start: float) -> None:
        """One node: the command over the step that ends at t, its fix (None if it has none)."""
        if self.shown:
            return
        if abs(v) >= self.min_speed and math.copysign(1.0, v) != self._sign:
            if self._sign != 0.0:
                self._reversed_at = t
            self._sign, self._anchor, self._commanded = math.copysign(1.0, v), self._last_fix, 0.0
        self._commanded += max(0.0, self._sign * v) * dt
        if gnss is None:
            return
        self._last_fix = gnss.copy()
        if self._sign == 0.0:
            return
        if self._anchor is None:
            self._anchor, self._commanded = self._last_fix, 0.0
            return
        sigma = math.sqrt(float(np.max(gnss_var)))
        moved = float(np.linalg.norm(gnss - self._anchor))
        self.shown = (self.sigmas * sigma <= moved <= self._commanded + 3.0 * sigma
                      and self._reversed_at < window_start)


@dataclass
class _Node:
    t: float
    control: np.ndarray  # command over the step that ends at this node
    gnss: Optional[np.ndarray]
    gnss_var: np.ndarray
    compass: Optional[float]
    tilt: float  # sin(roll) over the step that ends at this node
    est: np.ndarray  # latest solved (or predicted) state
    var: np.ndarray  # its variance (diagonal)
    changing: bool = False  # the traction was changing over the step that ends here


@dataclass
class Estimate:
    t: float  # stamp of the window's last node
    state: np.ndarray  # (x, y, yaw) there
    m: np.ndarray  # (mu, nu, dtheta, kappa)
    covariance: np.ndarray  # [6, 6] over (x, y, yaw, mu, nu, dtheta)
    solve_ms: float = 0.0
    iterations: int = 0


UpdateKind = Literal["solved", "waiting", "deferred", "outlier", "failed", "rejected"]


@dataclass
class Update:
    kind: UpdateKind
    estimate: Optional[Estimate] = None
    reason: str = ""
    compass_outliers: int = 0
    solution: Optional[Solution] = field(default=None, repr=False)


class MovingHorizon:
    def __init__(self, nmhe: NmheSettings, gate: GateSettings, cmd_timeout_s: float = 0.5):
        self.cfg, self.gate = nmhe, gate
        self.dt_nominal = 1.0 / nmhe.rate_hz
        self.problem = NmheProblem(nmhe.nodes, max_iter=nmhe.max_iter, tol=nmhe.tol,
                                   max_side_slip=nmhe.max_side_slip)
        self._cmd_timeout_s = cmd_timeout_s
        self.restarts = 0  # windows started over because the fixes left the prediction
        self.restart()

    def restart(self) -> None:
        """Forget everything, inputs included (the clock went back)."""
        keep = 2.0 * self.cfg.nodes * self.dt_nominal + 1.0
        self.commands = CommandHistory(self._cmd_timeout_s, keep)
        self.compass = AngleHistory(max_gap_s=0.1, keep_s=keep)
        self.roll = AngleHistory(max_gap_s=0.1, keep_s=keep)
        self.reset()

    def reset(self, offset: Optional[tuple[float, float]] = None) -> None:
        """Forget the window and the estimate (the inputs stay), but for `offset`, a compass offset
        (value, information) that was learned: it is the mounting's, whatever made the window wrong."""
        self.nodes: deque[_Node] = deque()
        self.estimate: Optional[Estimate] = None
        # Information on m from the fixes that have left the window: the arrival prior's weight.
        self._m_info = np.asarray(self.cfg.initial_P_m, float).copy()
        self.heading = OneWayTrack(self.cfg.heading_track_sigmas, self.cfg.heading_min_speed)
        self.assumed_offset = float(self.cfg.initial_m[DTHETA])
        if offset is not None:
            self.assumed_offset, self._m_info[DTHETA] = offset
            self.heading.shown = True
        self._first_P_m = self._m_info.copy()  # the arrival weight on m until the window first slides
        self._m_var = 1.0 / self._m_info
        self._solved_with: tuple[np.ndarray, float] = (self._m_info, 1.0)  # (prior weight, fixes weighed)
        self._prior: Optional[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = None
        self._consecutive_outliers = 0
        self._cusum = np.zeros(2)  # along-track innovations, ahead of and behind the prediction
        self._cusum_since = np.full(2, math.inf)  # when each side last rose from zero: the change's onset
        self._changing_until = -math.inf

    @property
    def traction_changing(self) -> bool:
        """Whether the newest node lies in a detected traction change (the window forgets fast)."""
        return bool(self.nodes) and self.nodes[-1].changing

    @property
    def dtheta_sigma(self) -> float:
        return math.sqrt(float(self._m_var[DTHETA]))

    # ------------------------------------------------------------------ inputs
    def add_command(self, t: float, v: float, omega: float) -> None:
        self.commands.add(t, v, omega)

    def add_imu(self, t: float, compass_yaw: float, roll: float) -> None:
        self.compass.add(t, compass_yaw)
        self.roll.add(t, roll)

    def tilt(self, t: float) -> float:
        """sin(roll) at t; level where the IMU has no reading near it."""
        roll = self.roll.at(t)
        return 0.0 if roll is None else math.sin(roll)

    def add_gnss(self, t: float, xy: np.ndarray, var_xy: np.ndarray, solve: bool = True) -> Update:
        """Add a fix; solve the window unless `solve` is False (a newer fix is already waiting)."""
        xy, var_xy = np.asarray(xy, float)[:2], np.maximum(np.asarray(var_xy, float)[:2], 1e-8)
        if self.nodes and t <= self.nodes[-1].t:
            return Update("rejected", self.estimate, reason="fix not newer than the window's last")
        innovation = self._innovation(t, xy, var_xy) if self.estimate is not None else None
        if innovation is not None and innovation[0]:
            self._consecutive_outliers += 1
            if self._consecutive_outliers <= self.gate.max_consecutive:
                return Update("outlier", self.estimate, reason="fix outside the gate")
            # the prediction, not the fixes, must be wrong: start over from this fix (a mounting's offset stays)
            known = self.heading.shown and self.dtheta_sigma < 0.1
            self.restarts += 1
            self.reset((float(self.estimate.m[DTHETA]), float(self._m_info[DTHETA])) if known else None)
            innovation = None  # against a prediction just discarded: no evidence of a traction change
        self._consecutive_outliers = 0
        if innovation is not None:
            self._watch_traction(t, innovation[1])
        compass_outliers = self._append(t, xy, var_xy)
        if not solve:
            return Update("deferred", self.estimate, reason="a newer fix is waiting", compass_outliers=compass_outliers)
        fixes = sum(n.gnss is not None for n in self.nodes)
        if fixes < self.cfg.min_fixes:
            return Update("waiting", self.estimate, reason=f"{fixes} of {self.cfg.min_fixes} fixes in the window",
                          compass_outliers=compass_outliers)
        solution = self._solve()
        if not solution.success:
            return Update("failed", self.estimate, reason="solver did not converge", solution=solution,
                          compass_outliers=compass_outliers)
        self._accept(solution)
        return Update("solved", self.estimate, solution=solution, compass_outliers=compass_outliers)

    # ------------------------------------------------------------------ prediction and gates
    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """State and position variance at t from the latest estimate, by the model and the commands."""
        est = self.estimate
        state, t_from = est.state.copy(), est.t
        var = np.diag(est.covariance)[:2].copy()
        mu, nu, kappa = est.m[MU], est.m[NU], est.m[SIDE_SLIP]
        steps = max(1, int(math.ceil((t - t_from) / self.dt_nominal - 1e-9)))
        h = (t - t_from) / steps
        for i in range(steps):
            u = self.commands.average(t_from + i * h, t_from + (i + 1) * h)
            state = step_numpy(state, u, mu, nu, h, -kappa * self.tilt(t_from + (i + 0.5) * h))
            var += 1.0 / np.asarray(self.cfg.P_q[:2]) + (h * u[0]) ** 2 * est.covariance[3, 3]
        return state, var

    def _innovation(self, t: float, xy: np.ndarray, var_xy: np.ndarray) -> tuple[bool, float]:
        """(is the fix outside the gate, its along-track innovation in sigmas) against the prediction."""
        pred, var = self.predict(t)
        err, var = xy - pred[:2], var + var_xy
        heading = np.array([math.cos(pred[2]), math.sin(pred[2])])
        along = float(err @ heading / math.sqrt(heading**2 @ var))
        if np.linalg.norm(err) <= self.gate.gnss_floor_m:
            return False, along
        return float(np.sqrt(np.sum(err**2 / var))) > self.gate.gnss_sigma, along

    def _watch_traction(self, t: float, along: float) -> None:
        """Two-sided CUSUM on the along-track innovations: fixes that keep landing ahead of (or behind)
        where the estimated mu puts the robot mean the traction has changed. The steps from the change's
        onset until change_hold_s after its detection are marked: the window forgets fast across them."""
        k, h = self.cfg.change_drift, self.cfg.change_threshold
        rising = self._cusum == 0.0
        self._cusum = np.maximum(0.0, self._cusum + np.array([along, -along]) - k)
        self._cusum_since = np.where(rising & (self._cusum > 0.0), t, self._cusum_since)
        side = int(np.argmax(self._cusum))
        if self._cusum[side] > h:
            onset = self._cusum_since[side]
            for node in self.nodes:
                node.changing = node.changing or node.t >= onset
            self._cusum[:] = 0.0
            self._cusum_since[:] = math.inf
            self._changing_until = t + self.cfg.change_hold_s

    # ------------------------------------------------------------------ the window
    def _append(self, t: float, xy: np.ndarray, var_xy: np.ndarray) -> int:
        fills: list[float] = []
        if self.nodes:
            last = self.nodes[-1].t
            gap_steps = int(round((t - last) / self.dt_nominal))
            if t - last > 1.5 * self.dt_nominal:
                first = max(1, gap_steps - (self.cfg.nodes - 1))
                fills = [last + k * (t - last) / gap_steps for k in range(first, gap_steps)]
        compass_outliers = 0
        for tn in fills + [t]:
            is_fix = tn == t
            compass_outliers += self._push(tn, xy if is_fix else None, var_xy)
        return compass_outliers

    def _push(self, t: float, xy: Optional[np.ndarray], var_xy: np.ndarray) -> int:
        t_prev = self.nodes[-1].t if self.nodes else t
        control = self.commands.average(t_prev, t)
        compass = self.compass.at(t)
        if self.estimate is not None:
            est, var3 = self.predict(t)
            var = np.r_[var3, self.estimate.covariance[2, 2] + 1.0 / self.cfg.P_q[2]]
        else:
            est = np.array([*(xy if xy is not None else self.nodes[-1].est[:2]),
                            (compass if compass is not None else 0.0) - self.assumed_offset])
            var = 1.0 / np.asarray(self.cfg.initial_P_x)
        outlier = 0
        if compass is not None and self.estimate is not None and self._m_var[DTHETA] < 0.1**2:
            innovation = wrap_angle(compass - est[2] - self.estimate.m[DTHETA])
            if abs(innovation) > self.gate.compass_rad:
                compass, outlier = None, 1
        self.nodes.append(_Node(t, control, None if xy is None else xy.copy(), var_xy.copy(), compass,
                                self.tilt(0.5 * (t_prev + t)), est, var, changing=t <= self._changing_until))
        while len(self.nodes) > self.cfg.nodes:
            self.nodes.popleft()
            first = self.nodes[0]
            m = self.estimate.m if self.estimate is not None else self._initial_m()
            P_x = np.minimum(np.asarray(self.cfg.P_x), 1.0 / np.maximum(first.var, 1e-12))
            P_m = np.minimum(np.asarray(self.cfg.P_m), self._m_info)
            self._prior = (first.est.copy(), m.copy(), P_x, P_m)
        self.heading.add(t, t - t_prev, float(control[0]), xy, var_xy, self.nodes[0].t)
        return outlier

    def _window(self) -> tuple[Window, np.ndarray, tuple[np.ndarray, float]]:
        """The problem data, the initial guess, and (the arrival weight on m that informs it, the fixes
        weighed in)."""
        n, nodes = self.cfg.nodes, list(self.nodes)
        pad = n - len(nodes)
        sqrt_pw = np.sqrt(np.asarray(self.cfg.P_w))
        gnss = np.zeros((n, 2))
        gnss_w = np.zeros((n, 2))
        compass = np.zeros(n)
        compass_w = np.zeros(n)
        controls = np.zeros((n - 1, 2))
        tilt = np.zeros(n - 1)
        dt = np.full(n - 1, self.dt_nominal)
        states = np.empty((n, 3))
        sqrt_pq = np.tile(np.sqrt(np.asarray(self.cfg.P_q)), (n - 1, 1))
        fixes_weighed = 0.0
        # A node's weight: one forgetting factor per later step, the short one across a traction change,
        # so what was driven before the change fades fast and what follows it builds a long memory.
        factors = [self.cfg.forgetting if node.changing else self.cfg.steady_forgetting for node in nodes[1:]]
        weights = np.sqrt(np.r_[np.cumprod(factors[::-1])[::-1], 1.0])
        for j, node in enumerate(nodes):
            k = pad + j
            states[k] = node.est
            age_weight = float(weights[j])
            if node.gnss is not None:
                fixes_weighed += age_weight**2
                gnss[k] = node.gnss
                gnss_w[k] = age_weight * (1.0 / np.sqrt(node.gnss_var) if self.cfg.use_gnss_covariance else sqrt_pw[:2])
            if node.compass is not None:
                compass[k], compass_w[k] = node.compass, age_weight * sqrt_pw[2]
            if j > 0:
                controls[k - 1], tilt[k - 1] = node.control, node.tilt
                dt[k - 1] = node.t - nodes[j - 1].t
                sqrt_pq[k - 1] *= age_weight
        states[:pad] = nodes[0].est
        if self._prior is not None:
            x_prior, m_prior, P_x, P_m = self._prior
        else:
            x_prior = nodes[0].est
            m_prior = self._initial_m()
            P_x, P_m = np.asarray(self.cfg.initial_P_x), self._first_P_m
        weighed = (np.asarray(P_m, float), max(fixes_weighed, 1.0))
        if not self.heading.shown:
            m_prior, P_m = np.array(m_prior, float), np.array(P_m, float)
            m_prior[DTHETA], P_m[DTHETA] = self.assumed_offset, self.cfg.heading_hold_sigma**-2
            m_prior[SIDE_SLIP], P_m[SIDE_SLIP] = self.cfg.initial_m[SIDE_SLIP], self.cfg.heading_hold_sigma**-2
        window = Window(gnss=gnss, gnss_sqrt_w=gnss_w, compass=compass, compass_sqrt_w=compass_w,
                        controls=controls, tilt=tilt, dt=dt, x_prior=x_prior, m_prior=m_prior,
                        sqrt_P_x=np.sqrt(P_x), sqrt_P_m=np.sqrt(P_m), sqrt_P_q=sqrt_pq)
        m0 = self.estimate.m if self.estimate is not None else m_prior
        if not self.heading.shown:
            m0 = np.array(m0, float)
            m0[[DTHETA, SIDE_SLIP]] = m_prior[[DTHETA, SIDE_SLIP]]
        if self.heading.shown and self._m_var[DTHETA] > 0.1**2:
            states, m0 = self._heading_from_track(states, pad, m0)
        return window, self.problem.initial_guess(states, m0), weighed

    def _initial_m(self) -> np.ndarray:
        m = np.array(self.cfg.initial_m, float)
        m[DTHETA] = self.assumed_offset
        return m

    def _heading_from_track(self, states: np.ndarray, pad: int, m0: np.ndarray):
        """While the compass offset is unknown, start yaw and dtheta from the GNSS track, if it moved."""
        nodes = [n for n in self.nodes if n.gnss is not None]
        if len(nodes) < 2:
            return states, m0
        a, b = nodes[0], nodes[-1]
        d = b.gnss - a.gnss
        v = self.commands.average(a.t, b.t)[0]
        if np.linalg.norm(d) < 5.0 * math.sqrt(float(np.max(b.gnss_var))) or abs(v) < 1e-3:
            return states, m0
        track = math.atan2(d[1], d[0]) + (math.pi if v < 0 else 0.0)
        # the course is the heading turned by the crab angle (the other way in reverse)
        crab = -m0[SIDE_SLIP] * math.copysign(1.0, v)
        offsets = [n.compass - track + crab * n.tilt for n in self.nodes if n.compass is not None]
        if not offsets:
            return states, m0
        dtheta = math.atan2(np.mean(np.sin(offsets)), np.mean(np.cos(offsets)))
        states = states.copy()
        for j, node in enumerate(self.nodes):
            if node.compass is not None:
                states[pad + j, 2] = node.compass - dtheta
        states[:pad, 2] = states[pad, 2]
        m0 = np.array(m0, float)
        m0[DTHETA] = dtheta
        return states, m0

    def _solve(self) -> Solution:
        window, w0, self._solved_with = self._window()
        return self.problem.solve(window, w0, self.cfg.solver)

    def _accept(self, solution: Solution) -> None:
        if not self.heading.shown:
            self._unknown_offset(solution)
        pad = self.cfg.nodes - len(self.nodes)
        for j, node in enumerate(self.nodes):
            node.est = solution.states[pad + j].copy()
            node.var = solution.state_var(pad + j).copy()
        self._m_var = solution.m_var.copy()
        # The next window shares all but one fix with this one: taking this posterior as its prior would
        # count those fixes again at every slide, and m (dtheta above all, which no cap holds) would lock
        # onto its first noisy values. The prior gains one fix's share of what this window added.
        prior, fixes = self._solved_with
        gained = np.maximum(1.0 / np.maximum(self._m_var, 1e-12) - prior, 0.0)
        self._m_info = prior + gained / fixes
        last = self.nodes[-1]
        self.estimate = Estimate(t=last.t, state=last.est.copy(), m=solution.m.copy(),
                                 covariance=solution.covariance.copy(), solve_ms=solution.solve_ms,
                                 iterations=solution.iterations)

    def _unknown_offset(self, solution: Solution) -> None:
        """A held dtheta is assumed, not known. The EKF gets the held solution (its yaw follows the compass
        and the assumed offset), but the window's own bookkeeping treats dtheta as unknown: its variance
        is its informative prior's, every node's yaw (= compass - dtheta) inherits it, so no arrival prior
        pins the yaw once the offset is free, and the held windows add nothing to its arrival weight.
        The side slip is held with it and as unknown: free, it took up the assumed offset's error."""
        n, prior = self.cfg.nodes, self._solved_with[0]
        var = 1.0 / float(prior[DTHETA])
        solution.marginal_var[2: 3 * n: 3] += var
        solution.marginal_var[3 * n + DTHETA] = var
        solution.marginal_var[3 * n + SIDE_SLIP] = 1.0 / float(prior[SIDE_SLIP])
