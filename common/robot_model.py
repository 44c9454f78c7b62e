"""The skid-steer traction model of DESIGN.md, shared by estimator and controller.

    x_dot = mu * (v cos(beta) cos(yaw) - |v| sin(beta) sin(yaw))
    y_dot = mu * (v cos(beta) sin(yaw) + |v| sin(beta) cos(yaw))
    yaw_dot = nu * omega

beta is the crab angle, the side slip: the robot's course (driving forward) is its heading turned
by beta, and a robot reversing slides to the same side. With beta = 0 (the default) this is the
paper's model, x_dot = mu v cos(yaw), y_dot = mu v sin(yaw). The estimator gives beta its side-slope
form (services/estimator/nmhe.py); the controller's rollouts leave it 0.

Three forms of the same forward-Euler step: numpy (simulation, tests, label
projection), casadi (the NMHE) and torch (batched MPPI rollouts). They are
tested equal, so the estimator learns exactly the model the controller uses.
State is (x, y, yaw) in the world frame, control is (v, omega) in the base frame.
"""
from __future__ import annotations

import math

import numpy as np

STATE_DIM = 3
CONTROL_DIM = 2


def wrap_angle(a):
    """Wrap an angle (scalar or numpy array) to [-pi, pi)."""
    return (np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi


def step_numpy(state: np.ndarray, control: np.ndarray, mu, nu, dt: float, crab=0.0) -> np.ndarray:
    """One Euler step; broadcasts over leading dimensions of state [..., 3] and control [..., 2]."""
    x, y, yaw = state[..., 0], state[..., 1], state[..., 2]
    v, omega = control[..., 0], control[..., 1]
    ahead, aside = mu * v * np.cos(crab), mu * np.abs(v) * np.sin(crab)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([x + dt * (ahead * c - aside * s), y + dt * (ahead * s + aside * c), yaw + dt * nu * omega],
                    axis=-1)


def step_casadi(state, control, mu, nu, dt, crab=0.0):
    """The same step on casadi symbols (SX or MX column vectors)."""
    import casadi as ca

    ahead, aside = mu * control[0] * ca.cos(crab), mu * ca.fabs(control[0]) * ca.sin(crab)
    c, s = ca.cos(state[2]), ca.sin(state[2])
    return ca.vertcat(state[0] + dt * (ahead * c - aside * s), state[1] + dt * (ahead * s + aside * c),
                      state[2] + dt * nu * control[1])


def step_torch(state, control, mu, nu, dt: float):
    """The same step on torch tensors with beta = 0 (the controller's rollouts), batched over leading
    dimensions; mu may be per-sample."""
    import torch

    x, y, yaw = state.unbind(-1)
    v, omega = control.unbind(-1)
    return torch.stack(
        (x + dt * mu * v * torch.cos(yaw), y + dt * mu * v * torch.sin(yaw), yaw + dt * nu * omega), dim=-1
    )


def rollout_numpy(state0: np.ndarray, controls: np.ndarray, mu, nu, dt: float) -> np.ndarray:
    """Integrate a control sequence [T, 2] from state0 [3]; returns states [T + 1, 3]."""
    states = np.empty((len(controls) + 1, STATE_DIM))
    states[0] = state0
    for k, u in enumerate(controls):
        states[k + 1] = step_numpy(states[k], u, mu, nu, dt)
    return states
