"""MPPI over the traversability-aware robot model: sample, roll out, score, average, smooth.

Usable without Zenoh:

    opt = MppiOptimizer(ControllerSettings(samples=4096))
    command, plan = opt.step((x, y, yaw), mu_map_or_None, (goal_x, goal_y), nu)

The whole update is `step`; samples are a batch dimension everywhere (no Python loop over them).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from scipy.signal import savgol_filter

from services.controller.cost_to_go import CostToGo, along, time_to_goal
from services.controller.critics import CriticInput, Reference, build_critics
from services.controller.maps import MapMemory, MuMap, footprint_ring, map_from_message
from services.controller.motion import Rollouts, limit_controls, rollout
from services.controller.rollout_cost import available as fused_available, fused_weights, rollout_cost
from services.controller.settings import ControllerSettings


@dataclass
class PlanResult:
    trajectory: np.ndarray  # [T + 1, 3] optimal (x, y, yaw), world frame
    controls: np.ndarray  # [T, 2] optimal (v, omega)
    rollouts: np.ndarray  # [n, T + 1, 3] a subsample of the sampled rollouts, world frame
    rollout_costs: np.ndarray  # [n]
    cost_min: float
    cost_mean: float
    best_mean_mu: float  # mean mu along the lowest-cost rollout beyond the near field (all of it if it stays inside)
    feasible: bool  # best_mean_mu >= feasible_mu, or the rollout never leaves the near field
    solve_ms: float
    samples: int


def _interpolation_matrix(steps: int, every: int) -> np.ndarray:
    """[knots, steps] weights that interpolate knot values linearly onto every step."""
    knots = math.ceil((steps - 1) / every) + 1
    W = np.zeros((knots, steps))
    for t in range(steps):
        k, frac = divmod(t, every)
        if k + 1 < knots:
            W[k, t], W[k + 1, t] = 1.0 - frac / every, frac / every
        else:
            W[k, t] = 1.0
    return W


def _savgol_matrix(steps: int, window: int, order: int) -> Optional[np.ndarray]:
    """S with S @ x == savgol_filter(x) for sequences of `steps` samples (None: no smoothing)."""
    window = min(window, steps if steps % 2 else steps - 1)
    if window <= order or window < 3:
        return None
    return savgol_filter(np.eye(steps), window, order, axis=0, mode="interp")


def _pose_of(state) -> tuple[float, float, float, float]:
    """(x, y, yaw, mu) from a common.messages.State or an (x, y, yaw) sequence."""
    if hasattr(state, "pose"):
        return state.pose.x, state.pose.y, state.pose.yaw, state.mu
    x, y, yaw = (float(v) for v in state)
    return x, y, yaw, 1.0


class MppiOptimizer:
    def __init__(self, settings: ControllerSettings, device: Optional[str] = None):
        s = self.settings = settings
        self.device = torch.device(device or settings.resolved_device())
        self.K, self.T, self.dt = settings.resolved_samples(str(self.device)), settings.horizon, settings.dt
        f32 = dict(device=self.device, dtype=torch.float32)
        self.sigma = torch.tensor([s.sigma_v, s.sigma_omega], **f32).view(2, 1, 1)
        self.knots_to_steps = torch.tensor(_interpolation_matrix(self.T, s.noise_knot_every), **f32)
        S = _savgol_matrix(self.T, s.savgol_window, s.savgol_order)
        self.smoother = None if S is None else torch.tensor(S.T, **f32)
        self.dv = None if s.accel_max is None else s.accel_max * s.dt
        self.domega = None if s.alpha_max is None else s.alpha_max * s.dt
        self.v_bound = max(abs(s.v_min), s.v_max)
        self.footprint = footprint_ring(s.footprint_radius, s.footprint_ring_points)
        self.critics = build_critics(s)
        self.fused = s.fused_rollout_cost and fused_available(self.device)
        self.generator = torch.Generator(self.device).manual_seed(s.seed)
        self.memory: Optional[MapMemory] = None
        self.route_memory: Optional[MapMemory] = None
        self._route_cells: Optional[tuple] = None  # (mu, remembered, origin, resolution, stamp) after the last fold
        self.route: Optional[CostToGo] = None
        self._route_for: Optional[tuple[float, float, float]] = None  # (goal x, goal y, map stamp)
        self.reset()

    def prepare_map(self, msg) -> MuMap:
        """A received TraversabilityMap as this optimizer's lookup (its footprint, clearance and device).

        Image-space maps are folded into the map memory (when memory_s > 0) and the memory is returned;
        every map is also folded into the route's memory (when route is on)."""
        s = self.settings
        stamp = msg.source_stamp or msg.header.stamp
        if msg.kind == "image":
            at = (msg.pose.x, msg.pose.y)
        else:  # a BEV grid is centred on the robot
            at = (msg.origin_x + msg.resolution * (msg.mu.shape[1] - 1) / 2,
                  msg.origin_y + msg.resolution * (msg.mu.shape[0] - 1) / 2)
        if msg.kind == "image" and (s.memory_s > 0 or s.route):
            latest = map_from_message(msg, device=self.device)
            self._fold_route(latest, at, stamp)
            if s.memory_s > 0:
                if self.memory is None:
                    self.memory = MapMemory(s.memory_size, s.memory_resolution, s.memory_s, self.footprint,
                                            s.clearance_mu, self.device)
                return self.memory.update(latest, at, stamp)
            return map_from_message(msg, self.footprint, s.clearance_mu, self.device)
        grid = map_from_message(msg, self.footprint, s.clearance_mu, self.device)
        self._fold_route(grid, at, stamp)
        return grid

    def _fold_route(self, latest: MuMap, at, stamp: float) -> None:
        """The route's own memory: wider and longer-lived than MPPI's, so a building the camera saw a
        while ago still bends the route after it has left the view."""
        s = self.settings
        if not s.route:
            return
        if self.route_memory is None:
            self.route_memory = MapMemory(s.route_memory_size, s.route_memory_resolution, s.route_memory_s)
        m = self.route_memory
        remembered = m.fold(latest, at, stamp)
        # One snapshot, swapped in whole: maps are folded on their own thread while the control thread plans.
        self._route_cells = (m.mu.copy(), remembered, m.origin.copy(), m.resolution, stamp)

    def update_route(self, goal, xy) -> Optional[CostToGo]:
        """The time-to-goal field over the route memory, recomputed for a new goal or every route_every_s;
        for the same goal, the last route from xy is kept unless another is clearly faster."""
        s = self.settings
        if not s.route or self._route_cells is None:
            self.route = None
            return None
        mu, remembered, origin, resolution, stamp = self._route_cells
        key, goal = self._route_for, (float(goal[0]), float(goal[1]))
        if self.route is None or key[:2] != goal or not 0 <= stamp - key[2] < s.route_every_s:
            same_goal = self.route is not None and key[:2] == goal
            keep = self.route.polyline(xy, goal, s.route_memory_size / 2) if same_goal else None
            self.route = time_to_goal(mu, remembered, origin, resolution, goal, s.v_max, s.route_unknown_mu,
                                      s.clearance_mu, s.route_blocked_mu, s.route_inflation, keep, s.route_keep_pace)
            self._route_for = (*goal, stamp)
        return self.route

    def aim(self, goal, xy) -> tuple[float, float]:
        """Where the robot should look from xy: `route_lookahead` metres down the route, or the goal
        itself (without a route, and for the last metres)."""
        route = self.update_route(goal, xy)
        if route is None or math.hypot(goal[0] - xy[0], goal[1] - xy[1]) <= self.settings.route_lookahead:
            return float(goal[0]), float(goal[1])
        return tuple(float(c) for c in route.carrot(xy, goal, self.settings.route_lookahead))

    def _reference(self, goal, origin) -> Reference:
        """The route from the robot at the reference speed, one point per step, heading for the carrot
        (the straight line without a route, and for the last metres)."""
        s, T = self.settings, self.T
        speed = s.reference_speed or s.v_max
        gx, gy = goal[0] - origin[0], goal[1] - origin[1]
        route = self.update_route(goal, origin)
        if route is None or math.hypot(gx, gy) <= s.route_lookahead:
            return Reference.toward((gx, gy), T, self.dt, speed, self.device)
        path = route.polyline(origin, goal, T * self.dt * speed + s.route_lookahead) - np.asarray(origin)
        points = along(path, np.arange(T + 1) * (speed * self.dt))
        carrot = along(path, np.array([s.route_lookahead]))[0]
        return Reference(torch.as_tensor(points, dtype=torch.float32, device=self.device),
                         math.atan2(carrot[1], carrot[0]), math.hypot(gx, gy))

    def reset(self, last_command=(0.0, 0.0)) -> None:
        """Forget the warm start (new goal, after a stop); the next samples start from `last_command`."""
        self.U = torch.zeros(2, self.T, device=self.device)
        self.set_last_command(*last_command)

    def set_last_command(self, v: float, omega: float) -> None:
        """The command actually sent, when something other than the optimizer chose it (recovery, stop)."""
        self.u_last = torch.tensor([v, omega], device=self.device)

    def step(self, state, mu_map: Optional[MuMap], goal, nu: float = 1.0, *, plan: bool = True):
        """One MPPI iteration from `state` toward `goal` (x, y) -> ((v, omega), PlanResult or None)."""
        s, K, T = self.settings, self.K, self.T
        t0 = time.perf_counter()
        x0, y0, yaw0, mu_now = _pose_of(state)
        origin = (x0, y0)
        nu = float(min(max(nu, 0.0), 1.0))

        # Warm start: shift the previous optimum by one step, repeating its last control.
        U = torch.cat((self.U[:, 1:], self.U[:, -1:]), 1)
        # Smooth noise: Gaussian knots every few steps, linearly interpolated: [2, T, K].
        knots = torch.randn(2, self.knots_to_steps.shape[0], K, device=self.device, generator=self.generator)
        eps = (knots if s.noise_knot_every == 1 else torch.matmul(self.knots_to_steps.T, knots)).mul_(self.sigma)
        V = limit_controls(eps.add_(U.unsqueeze(-1)), self.u_last, s.v_min, s.v_max, s.omega_max, self.dv, self.domega)
        eps = V - U.unsqueeze(-1)  # the noise that survived the limits

        reference = self._reference(goal, origin)
        cost = self._cost(V, yaw0, mu_map, origin, nu, mu_now, reference)
        if s.control_cost_gamma > 0:
            precision_weighted = (U / self.sigma[:, :, 0] ** 2).view(1, 2 * T)
            cost.add_(torch.mm(precision_weighted, eps.view(2 * T, K))[0], alpha=s.control_cost_gamma)

        best = int(torch.argmin(cost))
        weights = torch.softmax((cost[best] - cost) / s.temperature, 0)
        U = (V.view(2 * T, K) @ weights).view(2, T)
        if self.smoother is not None:
            U = U @ self.smoother
        U[0].clamp_(s.v_min, s.v_max)
        U[1].clamp_(-s.omega_max, s.omega_max)
        self.U = U
        command = self._limited(U[:, 0])
        self.u_last = torch.tensor(command, device=self.device)

        result = None
        if plan:
            result = self._plan(V, cost, best, U, origin, yaw0, mu_map, nu, mu_now, reference, t0)
        return command, result

    def _cost(self, V, yaw0, mu_map, origin, nu, mu_now, reference) -> torch.Tensor:
        """The cost of V's rollouts over every critic [K]: fused on the CPU, else the torch reference."""
        s = self.settings
        if self.fused:
            return rollout_cost(V, yaw0, mu_map, origin, nu, self.dt, mu_now, s.near_field_radius, self.v_bound,
                                reference, fused_weights(s, reference), torch.get_num_threads(), keep=False)[1]
        inputs = CriticInput(self._rollout(V, yaw0, mu_map, origin, nu, mu_now, reference), V, reference)
        cost = self.critics[0](inputs)
        for critic in self.critics[1:]:
            cost += critic(inputs)
        return cost

    def _rollout(self, V, yaw0, mu_map, origin, nu, mu_now, reference) -> Rollouts:
        s = self.settings
        if self.fused:
            return rollout_cost(V, yaw0, mu_map, origin, nu, self.dt, mu_now, s.near_field_radius, self.v_bound,
                                reference, fused_weights(s, reference))[0]
        return rollout(V, yaw0, mu_map, origin, nu, self.dt, mu_now, s.near_field_radius, self.v_bound)

    def _limited(self, u: torch.Tensor) -> tuple[float, float]:
        """First control of the plan within the acceleration limits from the last command (smoothing may nudge it)."""
        v, omega = (float(a) for a in u.cpu())
        v_last, omega_last = (float(a) for a in self.u_last.cpu())
        if self.dv is not None:
            v = min(max(v, v_last - self.dv), v_last + self.dv)
        if self.domega is not None:
            omega = min(max(omega, omega_last - self.domega), omega_last + self.domega)
        return v, omega

    def _plan(self, V, cost, best, U, origin, yaw0, mu_map, nu, mu_now, reference, t0) -> PlanResult:
        """The plan's output, from the optimum's rollout, the best sample's and the published samples'
        (rolled out again here: the cost pass keeps no trajectories)."""
        s = self.settings
        n = min(s.rollouts_published, self.K)
        pick = torch.linspace(0, self.K - 1, n, device=self.device).long() if n else torch.zeros(0, dtype=torch.long)
        chosen = torch.cat((U.unsqueeze(-1), V[:, :, torch.cat((torch.tensor([best], device=self.device), pick))]), 2)
        r = self._rollout(chosen, yaw0, mu_map, origin, nu, mu_now, reference)  # [optimum, best, *published]

        def world(idx) -> np.ndarray:
            states = torch.stack((r.x[:, idx] + origin[0], r.y[:, idx] + origin[1], r.yaw[:, idx]), -1)
            return states.permute(1, 0, 2).cpu().numpy()

        # Near-field ground reads the estimator's mu for where the robot stands, which no plan can avoid:
        # feasibility asks whether the map shows traversable ground beyond it. Judging the near field too
        # would keep a robot whose estimate sits low at a standstill (a start-up transient, real mud;
        # mu is unobservable until it moves) from ever trying to drive; a plan that stays inside is
        # judged by its progress alone.
        path_mu = r.mu[1:, 1]
        ahead = r.x[1:, 1] ** 2 + r.y[1:, 1] ** 2 > s.near_field_radius ** 2
        leaves = bool(ahead.any())
        best_mean_mu = float(path_mu[ahead].mean() if leaves else path_mu.mean())
        return PlanResult(
            trajectory=world([0])[0],
            controls=U.T.cpu().numpy(),
            rollouts=world(slice(2, None)),
            rollout_costs=cost[pick].cpu().numpy(),
            cost_min=float(cost[best]),
            cost_mean=float(cost.mean()),
            best_mean_mu=best_mean_mu,
            feasible=best_mean_mu >= s.feasible_mu or not leaves,
            solve_ms=1e3 * (time.perf_counter() - t0),
            samples=self.K,
        )
