"""The skid-steer traction model of DESIGN.md, shared by estimator and controller.

    x_dot = mu * v * cos(yaw),  y_dot = mu * v * sin(yaw),  yaw_dot = nu * omega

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


def step_numpy(state: np.ndarray, control: np.ndarray, mu, nu, dt: float) -> np.ndarray:
    """One Euler step; broadcasts over leading dimensions of state [..., 3] and control [..., 2]."""
    x, y, yaw = state[..., 0], state[..., 1], state[..., 2]
    v, omega = control[..., 0], control[..., 1]
    return np.stack(
        [x + dt * mu * v * np.cos(yaw), y + dt * mu * v * np.sin(yaw), yaw + dt * nu * omega], axis=-1
    )


def step_casadi(state, control, mu, nu, dt):
    """The same step on casadi symbols (SX or MX column vectors)."""
    import casadi as ca

    return ca.vertcat(
        state[0] + dt * mu * control[0] * ca.cos(state[2]),
        state[1] + dt * mu * control[0] * ca.sin(state[2]),
        state[2] + dt * nu * control[1],
    )


def step_torch(state, control, mu, nu, dt: float):
    """The same step on torch tensors, batched over leading dimensions; mu may be per-sample."""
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
