"""The fused CPU pass (rollout_cost.c) against its torch reference, motion.rollout then the critics."""
import math

import numpy as np
import pytest
import torch

from services.controller.bench import GOAL, START, bench_map
from services.controller.critics import CriticInput, Reference, build_critics
from services.controller.maps import GridMuMap, footprint_ring
from services.controller.motion import rollout
from services.controller.optimizer import MppiOptimizer
from services.controller.rollout_cost import available, fused_weights, rollout_cost
from services.controller.settings import ControllerSettings

pytestmark = pytest.mark.skipif(not available(torch.device("cpu")), reason="no C compiler for rollout_cost.c")

SETTINGS = ControllerSettings(device="cpu")
IMAGE_MAP = bench_map(SETTINGS, "cpu")


def grid_map():
    rng = np.random.default_rng(2)
    mu = rng.random((61, 61)).astype(np.float32)
    mu[20:26, 30:40] = 0.05  # an obstacle, for the clearance critic
    return GridMuMap(mu, -3.0, -3.0, 0.1, footprint=footprint_ring(SETTINGS.footprint_radius, 8),
                     clearance_mu=SETTINGS.clearance_mu, valid=rng.random((61, 61)) > 0.2)


def controls(K=512, T=SETTINGS.horizon):
    g = torch.Generator().manual_seed(3)
    return torch.stack([torch.rand(T, K, generator=g) * 1.2 - 0.2, (torch.rand(T, K, generator=g) - 0.5) * 3.0])


@pytest.mark.parametrize("mu_map", [IMAGE_MAP, grid_map(), None], ids=["image", "grid", "none"])
@pytest.mark.parametrize("near_radius", [1.2, 0.0])
def test_fused_pass_equals_rollout_and_critics(mu_map, near_radius):
    V, origin, yaw0, nu, near_mu = controls(), (0.2, -0.1), 0.4, 0.9, 0.7
    reference = Reference.toward((GOAL[0] - origin[0], GOAL[1] - origin[1]), SETTINGS.horizon, SETTINGS.dt, 1.0, "cpu")
    expected = rollout(V, yaw0, mu_map, origin, nu, SETTINGS.dt, near_mu, near_radius, 1.0)
    expected_cost = sum(critic(CriticInput(expected, V, reference)) for critic in build_critics(SETTINGS))
    got, cost = rollout_cost(V, yaw0, mu_map, origin, nu, SETTINGS.dt, near_mu, near_radius, 1.0, reference,
                             fused_weights(SETTINGS, reference))
    for name in ("x", "y", "yaw", "cos", "sin"):
        torch.testing.assert_close(getattr(got, name), getattr(expected, name), atol=1e-5, rtol=0)
    # Looked-up planes: a float32 rounding of the position moves a lookup across a steep texel edge (valid 0 -> 1).
    for name in ("mu", "footprint_mu", "footprint_deficit"):
        torch.testing.assert_close(getattr(got, name), getattr(expected, name), atol=1e-4, rtol=0)
    torch.testing.assert_close(cost, expected_cost, rtol=1e-5, atol=1e-5)


def test_threads_split_the_samples_without_changing_the_result():
    V, mu_map = controls(1000), IMAGE_MAP
    reference = Reference.toward(GOAL, SETTINGS.horizon, SETTINGS.dt, 1.0, "cpu")
    weights = fused_weights(SETTINGS, reference)
    args = (V, START[2], mu_map, START[:2], 1.0, SETTINGS.dt, 1.0, 1.2, 1.0, reference, weights)
    one, cost_one = rollout_cost(*args, threads=1)
    three, cost_three = rollout_cost(*args, threads=3)
    assert torch.equal(cost_one, cost_three) and torch.equal(one.mu, three.mu) and torch.equal(one.x, three.x)


def test_optimizer_plans_the_same_on_either_path():
    fused = MppiOptimizer(SETTINGS.model_copy(update={"samples": 1024}), "cpu")
    reference = MppiOptimizer(SETTINGS.model_copy(update={"samples": 1024, "fused_rollout_cost": False}), "cpu")
    assert fused.fused and not reference.fused
    # One iteration from the same noise (later ones start from slightly different warm starts).
    (v, omega), plan = fused.step(START, IMAGE_MAP, GOAL, 0.9)
    (v_ref, omega_ref), plan_ref = reference.step(START, IMAGE_MAP, GOAL, 0.9)
    np.testing.assert_allclose(plan.rollout_costs, plan_ref.rollout_costs, rtol=1e-5)
    np.testing.assert_allclose(plan.rollouts, plan_ref.rollouts, atol=1e-5)
    assert math.isclose(v, v_ref, abs_tol=1e-4) and math.isclose(omega, omega_ref, abs_tol=1e-4)


@pytest.mark.parametrize("mu_map", [IMAGE_MAP, None], ids=["image", "none"])
def test_the_cost_only_pass_scores_as_the_full_one(mu_map):
    """keep=False (what the optimizer runs over all K samples) writes no trajectories and the same costs."""
    V = controls(300)  # not a multiple of the C tile, so the last tile is partial
    reference = Reference.toward(GOAL, SETTINGS.horizon, SETTINGS.dt, 1.0, "cpu")
    args = (V, START[2], mu_map, START[:2], 0.8, SETTINGS.dt, 0.6, 1.2, 1.0, reference, fused_weights(SETTINGS, reference))
    full, cost = rollout_cost(*args, threads=2)
    none, cost_only = rollout_cost(*args, threads=2, keep=False)
    assert full is not None and none is None
    assert torch.equal(cost, cost_only)
