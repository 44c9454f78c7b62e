"""The paper's nonlinear moving-horizon estimator as one casadi problem, built once per window size.

Over a window of N states X_0..X_{N-1} (x, y, yaw) and the parameters m = (mu, nu, dtheta, kappa):

    min  |X_0 - x_prior|^2_Px + |m - m_prior|^2_Pm
       + sum_k |X_{k+1} - f(X_k, u_k, mu, nu, dt_k, beta_k)|^2_Pq    (model of common.robot_model)
       + sum_k |gnss_k - X_k[:2]|^2_Pw,k + |compass_k - X_k[2] - dtheta|^2_Pw,k
    s.t. 0 <= mu, nu <= 1,  0 <= kappa <= kappa_max

The paper's model has no side slip; kappa adds it. On a side slope the weight's component across
the robot, W sin(roll), has to be carried by lateral traction, and a wheel on soil builds lateral
force with its slip angle, F_y = C_a alpha at small angles (C_a the cornering stiffness; Wong,
Theory of Ground Vehicles, on tyres on deformable ground: a fraction on soft soil of what it is on
firm ground, and falling as the wheel slips). So the robot crabs downhill by

    beta_k = -kappa tilt_k,   tilt_k = sin(roll) over step k,   kappa = W / C_a,

with roll from the IMU (REP 103: positive roll lifts the left side, so the robot slides right).
On level ground kappa does nothing and its prior holds it; its value is the ground's, like mu's.
Without it a course that runs off the heading on a slope can only be explained by the compass
offset, which then learns the slope instead of the mounting.

Every angle difference is wrapped with atan2(sin, cos), so dtheta and the yaws may sit on any
branch; dtheta is wrapped to [-pi, pi) after each solve. Missing measurements have weight 0
(the weights are parameters), so one built problem serves GNSS dropouts and a window that is
still filling. Two solvers minimise the same cost: ipopt (the reference) and a Levenberg-Marquardt
Gauss-Newton on casadi's residual and Jacobian with an exact active set for the bounds
(the fast default; tests check both reach the same optimum).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from threadpoolctl import ThreadpoolController

from common.robot_model import step_casadi, wrap_angle

MU, NU, DTHETA, SIDE_SLIP = 0, 1, 2, 3
M_DIM = 4
# The matrices are tiny: a multi-threaded BLAS spends more on waking threads than on the work,
# and on a loaded machine a 60x60 product can take milliseconds.
_BLAS = ThreadpoolController()


def _wrap(a):
    return ca.atan2(ca.sin(a), ca.cos(a))


@dataclass
class Window:
    """The data of one solve; arrays are over the N nodes (or the N - 1 steps between them)."""

    gnss: np.ndarray  # [N, 2] local ENU position (m); any value where its weight is 0
    gnss_sqrt_w: np.ndarray  # [N, 2] square roots of the weights, 0 = no fix
    compass: np.ndarray  # [N] compass yaw (rad) = yaw + dtheta
    compass_sqrt_w: np.ndarray  # [N]
    controls: np.ndarray  # [N - 1, 2] commanded (v, omega) between node k and k + 1
    tilt: np.ndarray  # [N - 1] sin(roll) over each step
    dt: np.ndarray  # [N - 1]
    x_prior: np.ndarray  # [3]
    m_prior: np.ndarray  # [4]
    sqrt_P_x: np.ndarray  # [3]
    sqrt_P_m: np.ndarray  # [4]
    sqrt_P_q: np.ndarray  # [N - 1, 3] per model step


@dataclass
class Solution:
    states: np.ndarray  # [N, 3]
    m: np.ndarray  # [4] mu, nu, dtheta (wrapped), kappa
    cost: float
    iterations: int
    success: bool
    solve_ms: float
    covariance: np.ndarray  # [6, 6] over (x, y, yaw) of the last node and (mu, nu, dtheta)
    marginal_var: np.ndarray = field(default=None)  # [N * 3 + 4] diagonal of the inverse Gauss-Newton Hessian

    def state_var(self, k: int) -> np.ndarray:
        return self.marginal_var[3 * k: 3 * k + 3]

    @property
    def m_var(self) -> np.ndarray:
        return self.marginal_var[-M_DIM:]


class NmheProblem:
    """The window problem for a fixed number of nodes; solve() is cheap, construction is done once.

    One instance evaluates into its own buffers: call it from one thread at a time."""

    def __init__(self, nodes: int, *, max_iter: int = 20, tol: float = 1e-7, max_side_slip: float = 6.0):
        if nodes < 2:
            raise ValueError("an NMHE window needs at least 2 nodes")
        self.nodes = n = nodes
        self.max_iter, self.tol = max_iter, tol
        self.n_w = 3 * n + M_DIM
        self._layout = {
            "gnss": (n, 2), "gnss_sqrt_w": (n, 2), "compass": (n,), "compass_sqrt_w": (n,),
            "controls": (n - 1, 2), "tilt": (n - 1,), "dt": (n - 1,), "x_prior": (3,), "m_prior": (M_DIM,),
            "sqrt_P_x": (3,), "sqrt_P_m": (M_DIM,), "sqrt_P_q": (n - 1, 3),
        }
        self.n_p = sum(int(np.prod(s)) for s in self._layout.values())
        w = ca.SX.sym("w", self.n_w)
        p = ca.SX.sym("p", self.n_p)
        r = self._residual(w, self._unpack_symbolic(p))
        self.n_r = r.shape[0]
        self._r = ca.Function("nmhe_r", [w, p], [r])
        self._rJ = ca.Function("nmhe_rJ", [w, p], [r, ca.densify(ca.jacobian(r, w))])
        # casadi's buffer interface evaluates straight into numpy memory: no DM conversions per call.
        self._in_w, self._in_p = np.zeros(self.n_w), np.zeros(self.n_p)
        self._out_r = np.zeros(self.n_r)
        self._out_Jt = np.zeros((self.n_w, self.n_r))  # casadi's column-major J is the row-major J'
        self._rJ_buffer, self._eval_rJ = self._rJ.buffer()  # the buffer must outlive its trigger
        self._rJ_buffer.set_arg(0, memoryview(self._in_w))
        self._rJ_buffer.set_arg(1, memoryview(self._in_p))
        self._rJ_buffer.set_res(0, memoryview(self._out_r))
        self._rJ_buffer.set_res(1, memoryview(self._out_Jt))
        self.lbw = np.full(self.n_w, -np.inf)
        self.ubw = np.full(self.n_w, np.inf)
        self.bounded = np.array([3 * n + MU, 3 * n + NU, 3 * n + SIDE_SLIP])
        self.lbw[self.bounded] = 0.0
        self.ubw[self.bounded] = (1.0, 1.0, max_side_slip)
        self._w, self._p = w, p
        self._diag = np.diag_indices(self.n_w)
        self._ipopt = None

    def residual_and_jacobian(self, w: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """r [n_r] and J' [n_w, n_r] at w (copies)."""
        self._in_w[:], self._in_p[:] = w, p
        self._eval_rJ()
        return self._out_r.copy(), self._out_Jt.copy()

    # ------------------------------------------------------------------ building
    def _unpack_symbolic(self, p):
        out, i = {}, 0
        for name, shape in self._layout.items():
            size = int(np.prod(shape))
            flat = p[i: i + size]
            # row-major [rows, cols] as casadi (column-major) reshape of the transposed shape
            out[name] = ca.reshape(flat, shape[1], shape[0]).T if len(shape) == 2 else flat
            i += size
        return out

    def _residual(self, w, d):
        n = self.nodes
        X = ca.reshape(w[: 3 * n], 3, n)  # column k = state k
        mu, nu, dtheta, kappa = (w[3 * n + i] for i in (MU, NU, DTHETA, SIDE_SLIP))
        res = []
        x0_err = X[:, 0] - d["x_prior"]
        res.append(d["sqrt_P_x"] * ca.vertcat(x0_err[0], x0_err[1], _wrap(x0_err[2])))
        m_err = ca.vertcat(mu, nu, dtheta, kappa) - d["m_prior"]
        res.append(d["sqrt_P_m"] * ca.vertcat(m_err[0], m_err[1], _wrap(m_err[2]), m_err[3]))
        for k in range(n - 1):
            pred = step_casadi(X[:, k], d["controls"][k, :].T, mu, nu, d["dt"][k], -kappa * d["tilt"][k])
            e = X[:, k + 1] - pred
            res.append(d["sqrt_P_q"][k, :].T * ca.vertcat(e[0], e[1], _wrap(e[2])))
        for k in range(n):
            res.append(d["gnss_sqrt_w"][k, :].T * (d["gnss"][k, :].T - X[:2, k]))
            res.append(d["compass_sqrt_w"][k] * _wrap(d["compass"][k] - X[2, k] - dtheta))
        return ca.vertcat(*res)

    def pack(self, window: Window) -> np.ndarray:
        parts = []
        for name, shape in self._layout.items():
            a = np.asarray(getattr(window, name), dtype=float)
            if a.shape != shape:
                raise ValueError(f"window.{name} has shape {a.shape}, the {self.nodes}-node problem needs {shape}")
            parts.append(a.ravel())
        return np.concatenate(parts)

    def initial_guess(self, states: np.ndarray, m: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(states, float).ravel(), np.asarray(m, float)])

    # ------------------------------------------------------------------ solving
    def solve(self, window: Window, w0: np.ndarray, solver: str = "gn") -> Solution:
        p = self.pack(window)
        w0 = np.clip(np.asarray(w0, float), self.lbw, self.ubw)
        if solver not in ("gn", "ipopt"):
            raise ValueError(f"unknown NMHE solver {solver!r} (gn or ipopt)")
        with _BLAS.limit(limits=1, user_api="blas"):
            t0 = time.perf_counter()
            if solver == "gn":
                w, r, Jt, iterations, success = self._solve_gn(w0, p)
            else:
                w, iterations, success = self._solve_ipopt(w0, p)
                r, Jt = self.residual_and_jacobian(w, p)
            solve_ms = 1e3 * (time.perf_counter() - t0)
            return self._solution(w, r, Jt, iterations, success, solve_ms)

    def _solution(self, w, r, Jt, iterations, success, solve_ms) -> Solution:
        """The solution with its Gauss-Newton covariance (J'J)^-1 from r and J' at w."""
        n = self.nodes
        finite = np.isfinite(w).all() and np.isfinite(r).all() and np.isfinite(Jt).all()
        cov_full = np.full((self.n_w, self.n_w), np.nan)
        if finite:
            H = Jt @ Jt.T
            H[self._diag] += 1e-9
            try:
                cov_full = np.linalg.inv(H)
            except np.linalg.LinAlgError:
                finite = False
        idx = np.r_[3 * (n - 1): 3 * n, 3 * n: 3 * n + 3]
        w = w.copy()
        w[3 * n + DTHETA] = float(wrap_angle(w[3 * n + DTHETA]))
        return Solution(
            states=w[: 3 * n].reshape(n, 3), m=w[3 * n:], cost=0.5 * float(r @ r) if finite else math.inf,
            iterations=iterations, success=bool(success and finite and np.isfinite(cov_full).all()),
            solve_ms=solve_ms, covariance=cov_full[np.ix_(idx, idx)], marginal_var=np.diag(cov_full).copy(),
        )

    def _solve_gn(self, w: np.ndarray, p: np.ndarray):
        """Levenberg-Marquardt Gauss-Newton; each step is the bound-constrained quadratic model's minimiser.

        Returns (w, r, J' at w, iterations, success)."""
        damping = 1e-6
        r, Jt = self.residual_and_jacobian(w, p)
        cost = float(r @ r)
        for it in range(1, self.max_iter + 1):
            H = Jt @ Jt.T
            g = Jt @ r
            H[self._diag] *= 1.0 + damping
            H[self._diag] += 1e-9
            step = self._box_step(H, g, w)
            if step is None:
                return w, r, Jt, it, False
            candidate = w + step
            # r and J together at the candidate: most steps are accepted, so J is rarely wasted
            r_new, Jt_new = self.residual_and_jacobian(candidate, p)
            cost_new = float(r_new @ r_new)
            if not math.isfinite(cost_new):
                return w, r, Jt, it, False
            small = np.linalg.norm(step) < self.tol * (1.0 + np.linalg.norm(w))
            if cost_new <= cost:
                w, r, Jt, cost = candidate, r_new, Jt_new, cost_new
                damping = max(damping * 0.1, 1e-9)
                if small:
                    return w, r, Jt, it, True
            else:
                if small:
                    return w, r, Jt, it, True  # at the optimum to rounding
                damping *= 10.0
                if damping > 1e8:
                    return w, r, Jt, it, False
        return w, r, Jt, self.max_iter, True  # the last iterate still decreased the cost; good enough to use

    def _box_step(self, H: np.ndarray, g: np.ndarray, w: np.ndarray):
        """argmin 0.5 s'Hs + g's subject to the bounds of w + s on mu, nu and kappa (exact active set)."""
        try:
            s = np.linalg.solve(H, -g)
        except np.linalg.LinAlgError:
            return None
        new = w[self.bounded] + s[self.bounded]
        if np.all((self.lbw[self.bounded] <= new) & (new <= self.ubw[self.bounded])):
            return s
        fixed: dict[int, float] = {}
        for _ in range(8):
            free = np.ones(self.n_w, bool)
            s = np.zeros(self.n_w)
            for i, target in fixed.items():
                free[i] = False
                s[i] = target - w[i]
            rhs = -(g[free] + H[np.ix_(free, ~free)] @ s[~free])
            try:
                s[free] = np.linalg.solve(H[np.ix_(free, free)], rhs)
            except np.linalg.LinAlgError:
                return None
            new = w + s
            violated = [i for i in self.bounded if i not in fixed and not (self.lbw[i] <= new[i] <= self.ubw[i])]
            if violated:
                for i in violated:
                    fixed[i] = self.lbw[i] if new[i] < self.lbw[i] else self.ubw[i]
                continue
            grad = H @ s + g  # multiplier sign: at a lower bound the cost must rise inward (grad >= 0)
            release = [i for i, b in fixed.items() if (b == self.lbw[i] and grad[i] < 0) or (b == self.ubw[i] and grad[i] > 0)]
            if not release:
                return s
            for i in release:
                del fixed[i]
        return s

    def _solve_ipopt(self, w0: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, int, bool]:
        if self._ipopt is None:
            r = self._r(self._w, self._p)
            nlp = {"x": self._w, "p": self._p, "f": 0.5 * ca.sumsqr(r)}
            opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-10,
                    "ipopt.max_iter": 200, "ipopt.warm_start_init_point": "yes"}
            self._ipopt = ca.nlpsol("nmhe_ipopt", "ipopt", nlp, opts)
        out = self._ipopt(x0=w0, p=p, lbx=self.lbw, ubx=self.ubw)
        stats = self._ipopt.stats()
        return np.asarray(out["x"]).ravel(), int(stats.get("iter_count", 0)), bool(stats["success"])
