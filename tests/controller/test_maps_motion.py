"""Map lookups against common.geometry, and the batched rollout against common.robot_model.step_torch."""
import math

import numpy as np
import pytest
import torch

from common.geometry import bilinear, pose_to_matrix, world_to_pixels
from common.robot_model import step_torch
from controller_sim import TEST_CAMERA, TEST_MOUNT, bev_message, image_message
from common.messages import Pose3
from services.controller.maps import (FP_DEFICIT, FP_MU, MU, NU, NU_VALID, VALID, GridMuMap, ImageMuMap, MapMemory,
                                      footprint_ring, map_from_message)
from services.controller.motion import headings, limit_controls, rollout

torch.manual_seed(0)


def random_image_map(pose=(1.0, 2.0, 0.3), max_range=5.0):
    rng = np.random.default_rng(0)
    mu = rng.random((TEST_CAMERA.height, TEST_CAMERA.width)).astype(np.float32)
    T_wb = pose_to_matrix(*pose)
    return mu, T_wb, ImageMuMap(mu, TEST_CAMERA, T_wb, TEST_MOUNT, max_range)


def test_image_map_projects_through_the_camera_at_the_capture_pose():
    mu, T_wb, m = random_image_map()
    rng = np.random.default_rng(1)
    # Ground points spread in front of the capture pose, in the world frame.
    ahead, side = rng.uniform(0.8, 3.0, 200), rng.uniform(-1.0, 1.0, 200)
    yaw = 0.3
    pts = np.stack([1.0 + ahead * math.cos(yaw) - side * math.sin(yaw), 2.0 + ahead * math.sin(yaw) + side * math.cos(yaw)], -1)
    uv, visible = world_to_pixels(np.column_stack([pts, np.zeros(len(pts))]), TEST_CAMERA, T_wb, TEST_MOUNT)
    inside = visible & (uv[:, 0] >= 1) & (uv[:, 0] <= TEST_CAMERA.width - 2) & (uv[:, 1] >= 1) & (uv[:, 1] <= TEST_CAMERA.height - 2)
    assert inside.sum() > 50
    expected = bilinear(mu, uv[inside, 0], uv[inside, 1])
    got = m.sample(pts[inside])
    np.testing.assert_allclose(got[MU].numpy(), expected, atol=2e-3)
    np.testing.assert_allclose(got[VALID].numpy(), 1.0, atol=1e-5)


def test_on_a_slope_the_image_map_lies_on_the_ground_the_robot_stands_on():
    """Captured nose up on a uniform 8-degree slope: a point of the slope ahead reads the pixel it is seen at."""
    rng = np.random.default_rng(2)
    mu = rng.random((TEST_CAMERA.height, TEST_CAMERA.width)).astype(np.float32)
    grade, yaw = math.tan(math.radians(8.0)), 0.3
    slope_z = lambda x, y: 0.5 + grade * ((x - 1.0) * math.cos(yaw) + (y - 2.0) * math.sin(yaw))
    T_wb = pose_to_matrix(1.0, 2.0, yaw, z=0.5, pitch=-math.radians(8.0))
    m = ImageMuMap(mu, TEST_CAMERA, T_wb, TEST_MOUNT, max_range=5.0)
    ahead, side = rng.uniform(0.8, 3.0, 200), rng.uniform(-1.0, 1.0, 200)
    pts = np.stack([1.0 + ahead * math.cos(yaw) - side * math.sin(yaw), 2.0 + ahead * math.sin(yaw) + side * math.cos(yaw)], -1)
    on_slope = np.column_stack([pts, slope_z(pts[:, 0], pts[:, 1])])
    uv, visible = world_to_pixels(on_slope, TEST_CAMERA, T_wb, TEST_MOUNT)
    inside = visible & (uv[:, 0] >= 1) & (uv[:, 0] <= TEST_CAMERA.width - 2) & (uv[:, 1] >= 1) & (uv[:, 1] <= TEST_CAMERA.height - 2)
    assert inside.sum() > 50
    got = m.sample(pts[inside])
    np.testing.assert_allclose(got[MU].numpy(), bilinear(mu, uv[inside, 0], uv[inside, 1]), atol=2e-3)
    np.testing.assert_allclose(got[VALID].numpy(), 1.0, atol=1e-5)


def test_image_map_is_zero_outside_view_behind_camera_and_beyond_range():
    mu, T_wb, m = random_image_map(pose=(0.0, 0.0, 0.0), max_range=3.0)
    pts = np.array([[-2.0, 0.0], [-0.5, 0.1], [0.5, 3.0], [4.0, 0.0], [10.0, 0.0], [0.0, 0.0]])
    got = m.sample(pts)
    np.testing.assert_array_equal(got[MU].numpy(), 0.0)
    np.testing.assert_array_equal(got[VALID].numpy(), 0.0)


def test_bev_map_samples_cells_and_is_zero_off_grid():
    mu = np.arange(20, dtype=np.float32).reshape(4, 5) / 20
    m = GridMuMap(mu, origin_x=1.0, origin_y=-1.0, resolution=0.5)
    got = m.sample(np.array([[1.0, -1.0], [2.0, -0.5], [1.25, -1.0], [0.0, 0.0], [10.0, 0.0]]))
    np.testing.assert_allclose(got[MU].numpy(), [mu[0, 0], mu[1, 2], (mu[0, 0] + mu[0, 1]) / 2, 0.0, 0.0], atol=1e-6)


def test_footprint_channels_average_the_ring():
    world = lambda x, y: np.where(y > 0.0, 0.0, 1.0).astype(np.float32)  # obstacle on the left half-plane
    m = map_from_message(bev_message(world), footprint_ring(0.35, 8), clearance_mu=0.3)
    fp = m.sample(np.array([[0.0, -2.0], [0.0, -0.2], [0.0, 2.0]]))
    assert fp[FP_MU, 0] == pytest.approx(1.0) and fp[FP_DEFICIT, 0] == pytest.approx(0.0)
    assert 0.5 < fp[FP_MU, 1] < 1.0 and fp[FP_DEFICIT, 1] == pytest.approx(1.0)  # touching the obstacle
    assert fp[FP_MU, 2] == pytest.approx(0.0)


def test_map_from_message_uses_the_messages_nu():
    pose = Pose3(x=0.5, y=-0.3, yaw=0.2)
    flat = lambda x, y: np.full_like(x, 0.9, np.float32)
    bev = map_from_message(with_nu(bev_message(flat)))
    points = np.array([[0.0, 0.0], [1.0, -0.5], [-2.0, 3.0]])
    got = bev.sample(points)
    np.testing.assert_allclose(got[NU].numpy(), nu_world(points[:, 0], points[:, 1]), atol=2e-3)
    np.testing.assert_allclose(got[NU_VALID].numpy(), 1.0)
    image = map_from_message(with_nu(image_message(flat, pose), pose))
    ahead = np.array([[pose.x + 2.0 * math.cos(pose.yaw), pose.y + 2.0 * math.sin(pose.yaw)]])
    seen = image.sample(ahead)
    assert image.has_nu and seen[NU_VALID, 0] == pytest.approx(1.0)
    assert seen[NU, 0] == pytest.approx(float(nu_world(ahead[:, 0], ahead[:, 1])[0]), abs=5e-3)
    assert image.sample(np.array([[pose.x - 2.0, pose.y]]))[NU_VALID, 0] == 0.0  # behind the camera: unseen
    # No nu in the message: none in the map.
    plain = map_from_message(image_message(flat, pose))
    assert not plain.has_nu and plain.sample(ahead)[NU_VALID, 0] == 0.0
    msg = bev_message(flat)
    msg.nu = np.ones((3, 3), np.float32)
    with pytest.raises(ValueError):
        map_from_message(msg)


def test_grid_from_array_puts_cell_zero_at_the_origin():
    mu = np.arange(12, dtype=np.float32).reshape(3, 4) / 12
    nu = 1.0 - mu
    m = GridMuMap.from_array(mu, origin=(2.0, -1.0), resolution=0.5, nu=nu)
    # Rows along +y, columns along +x.
    got = m.sample(np.array([[2.0, -1.0], [2.5, -1.0], [2.0, -0.5], [3.5, 0.0]]))
    np.testing.assert_allclose(got[MU].numpy(), [mu[0, 0], mu[0, 1], mu[1, 0], mu[2, 3]], atol=1e-6)
    np.testing.assert_allclose(got[NU].numpy(), [nu[0, 0], nu[0, 1], nu[1, 0], nu[2, 3]], atol=1e-6)
    assert m.has_nu and m.centre == (2.75, -0.5)
    plain = m.retextured(footprint_ring(0.2, 4), 0.3, keep_nu=False)
    assert not plain.has_nu and float(plain.sample(np.array([[2.5, -1.0]]))[MU, 0]) == pytest.approx(mu[0, 1])


def test_map_from_message_rejects_image_without_camera():
    msg = image_message(lambda x, y: np.ones_like(x, np.float32), Pose3())
    msg.camera = None
    with pytest.raises(ValueError):
        map_from_message(msg)


def nu_world(x, y):
    return (0.6 + 0.4 * np.cos(0.7 * x + 1.1 * y)).astype(np.float32)


def with_nu(msg, pose=None):
    """msg with nu_world as its nu (for an image map: at each pixel's ground point, as image_message's mu)."""
    if msg.kind == "bev":
        xs, ys = np.meshgrid(msg.origin_x + msg.resolution * np.arange(msg.mu.shape[1]),
                             msg.origin_y + msg.resolution * np.arange(msg.mu.shape[0]))
        msg.nu = nu_world(xs, ys)
    else:
        msg.nu = image_message(nu_world, pose).mu
    return msg


@pytest.mark.parametrize("map_nu", [False, True], ids=["scalar-nu", "map-nu"])
@pytest.mark.parametrize("kind", ["bev", "image"])
def test_rollout_equals_step_torch_with_mu_from_the_map(kind, map_nu):
    world = lambda x, y: (0.55 + 0.45 * np.sin(1.3 * x) * np.cos(0.9 * y)).astype(np.float32)
    pose = Pose3(x=0.5, y=-0.3, yaw=0.2)
    msg = bev_message(world) if kind == "bev" else image_message(world, pose)
    m = map_from_message(with_nu(msg, pose) if map_nu else msg)
    assert m.has_nu == map_nu
    gen = torch.Generator().manual_seed(0)
    K, T, dt, nu = 16, 20, 0.1, 0.8
    controls = torch.stack([torch.rand(T, K, generator=gen) * 1.0, torch.randn(T, K, generator=gen) * 0.5])
    r = rollout(controls, pose.yaw, m, (pose.x, pose.y), nu, dt)

    state = torch.tensor([[pose.x, pose.y, pose.yaw]] * K, dtype=torch.float64)
    for t in range(T + 1):
        seen = m.sample(state[:, :2].numpy()).double()
        assert torch.allclose(r.mu[t].double(), seen[MU], atol=2e-4), t
        assert torch.allclose(r.x[t].double() + pose.x, state[:, 0], atol=1e-4)
        assert torch.allclose(r.y[t].double() + pose.y, state[:, 1], atol=1e-4)
        assert torch.allclose(r.yaw[t].double(), state[:, 2], atol=1e-4)
        assert torch.allclose(r.cos[t].double(), torch.cos(state[:, 2]), atol=1e-4)
        if t < T:
            turn = seen[NU] + nu * (1.0 - seen[NU_VALID])  # the map's nu where it gives one, the scalar elsewhere
            state = step_torch(state, controls[:, t].T.double(), r.mu[t].double(), turn, dt)


def test_a_map_without_nu_keeps_the_precomputed_headings():
    m = map_from_message(bev_message(lambda x, y: np.full_like(x, 0.7, np.float32)))
    controls = torch.stack([torch.rand(20, 64), torch.randn(20, 64)])
    r = rollout(controls, 0.3, m, (0.1, 0.2), 0.8, 0.1, 0.9, 1.0, 1.0)
    yaw, cos, sin, _, _ = headings(controls, 0.3, 0.8, 0.1)
    assert not m.has_nu and torch.equal(r.yaw, yaw) and torch.equal(r.cos, cos) and torch.equal(r.sin, sin)


def test_rollout_turns_at_the_maps_nu_where_it_gives_one_and_the_scalar_elsewhere():
    mu = np.ones((40, 40), np.float32)
    nu = np.full(mu.shape, 0.3, np.float32)
    known = np.zeros(mu.shape, bool)
    known[:, :20] = True  # x < 0 (cell centres from -2.0 to -0.1): nu = 0.3; x > 0: the map says nothing of nu
    m = GridMuMap(mu, -2.0, -2.0, 0.1, nu=nu, nu_valid=known)
    assert m.has_nu
    turn_in_place = torch.stack([torch.zeros(10, 1), torch.ones(10, 1)])  # omega = 1 for 1 s
    for x, turned in ((-1.0, 0.3), (1.0, 0.8)):
        r = rollout(turn_in_place, 0.5, m, (x, 0.0), 0.8, 0.1)
        assert float(r.yaw[-1, 0] - r.yaw[0, 0]) == pytest.approx(turned, abs=1e-5)
        assert float(r.x[-1, 0]) == 0.0 and float(r.y[-1, 0]) == 0.0
    # Without nu anywhere the same map turns at the scalar everywhere.
    r = rollout(turn_in_place, 0.5, GridMuMap(mu, -2.0, -2.0, 0.1), (-1.0, 0.0), 0.8, 0.1)
    assert float(r.yaw[-1, 0] - r.yaw[0, 0]) == pytest.approx(0.8, abs=1e-5)


def test_a_map_whose_nu_is_the_scalar_rolls_out_as_one_without_nu():
    """The step-by-step headings (map nu) and the precomputed ones (no map nu) are the same model."""
    world = lambda x, y: (0.55 + 0.45 * np.sin(1.3 * x) * np.cos(0.9 * y)).astype(np.float32)
    msg = bev_message(world)
    plain = map_from_message(msg)
    msg.nu = np.full_like(msg.mu, 0.8)
    turning = map_from_message(msg)
    gen = torch.Generator().manual_seed(1)
    controls = torch.stack([torch.rand(30, 256, generator=gen), torch.randn(30, 256, generator=gen)])
    a = rollout(controls, 0.2, plain, (0.3, -0.2), 0.8, 0.1, 0.9, 1.0, 1.0)
    b = rollout(controls, 0.2, turning, (0.3, -0.2), 0.8, 0.1, 0.9, 1.0, 1.0)
    for name in ("x", "y", "yaw", "cos", "sin", "mu", "footprint_mu", "footprint_deficit"):
        torch.testing.assert_close(getattr(b, name), getattr(a, name), atol=1e-5, rtol=0)


def test_rollout_fills_unseen_ground_near_the_robot_only():
    m = map_from_message(bev_message(lambda x, y: np.ones_like(x, np.float32), x0=50.0, y0=50.0, size=1.0))  # seen nowhere near
    controls = torch.stack([torch.full((30, 1), 1.0), torch.zeros(30, 1)])
    r = rollout(controls, 0.0, m, (0.0, 0.0), 1.0, 0.1, near_mu=0.9, near_radius=0.8, v_bound=1.0)
    assert r.mu[0, 0] == pytest.approx(0.9)
    assert float(r.x[-1, 0]) == pytest.approx(0.8, abs=0.1)  # drives through the near field, stops where unseen


def test_limit_controls_respects_velocity_and_acceleration():
    gen = torch.Generator().manual_seed(0)
    samples = torch.randn(2, 30, 64, generator=gen) * 3
    out = limit_controls(samples, torch.tensor([0.2, -0.1]), -0.2, 1.0, 1.5, 0.15, 0.3)
    assert out[0].min() >= -0.2 - 1e-6 and out[0].max() <= 1.0 + 1e-6 and out[1].abs().max() <= 1.5 + 1e-6
    steps = torch.diff(out, dim=1, prepend=torch.tensor([0.2, -0.1]).view(2, 1, 1).expand(2, 1, 64))
    assert steps[0].abs().max() <= 0.15 + 1e-5 and steps[1].abs().max() <= 0.3 + 1e-5


def test_map_memory_keeps_what_left_the_view_and_forgets_it_later():
    world = lambda x, y: np.where(np.hypot(x - 2.0, y) < 0.4, 0.0, 0.8).astype(np.float32)
    memory = MapMemory(size_m=8.0, resolution=0.1, keep_s=2.0)
    seen = memory.update(map_from_message(image_message(world, Pose3())), (0.0, 0.0), stamp=0.0)
    assert seen.sample(np.array([[2.0, 0.0]]))[VALID, 0] == pytest.approx(1.0)
    assert seen.sample(np.array([[2.0, 0.0]]))[MU, 0] == pytest.approx(0.0, abs=0.05)
    assert seen.sample(np.array([[3.0, 0.0]]))[MU, 0] == pytest.approx(0.8, abs=0.05)
    # The robot turned away: the obstacle is out of view but still remembered.
    away = map_from_message(image_message(world, Pose3(yaw=math.pi)))
    assert away.sample(np.array([[2.0, 0.0]]))[VALID, 0] == 0.0
    kept = memory.update(away, (0.0, 0.0), stamp=1.0)
    assert kept.sample(np.array([[2.0, 0.0]]))[VALID, 0] == pytest.approx(1.0)
    assert kept.sample(np.array([[3.0, 0.0]]))[MU, 0] == pytest.approx(0.8, abs=0.05)
    # Moving the robot far recentres the grid and keeps the cells still inside it.
    moved = memory.update(away, (3.0, 0.5), stamp=1.5)
    assert moved.sample(np.array([[3.0, 0.0]]))[MU, 0] == pytest.approx(0.8, abs=0.05)
    forgot = memory.update(away, (3.0, 0.5), stamp=3.5)
    assert forgot.sample(np.array([[3.0, 0.0]]))[VALID, 0] == 0.0
    # A jump beyond the grid (an episode reset) starts a fresh grid around the new pose.
    jumped = memory.update(away, (-17.0, 30.0), stamp=4.0)
    assert jumped.sample(np.array([[-17.0, 30.0]]))[VALID, 0] == 0.0
    assert jumped.sample(np.array([[3.0, 0.0]]))[VALID, 0] == 0.0
    # The clock going back (a sim reset to a start inside the grid) forgets the other episode's ground.
    memory.update(map_from_message(image_message(world, Pose3())), (0.0, 0.0), stamp=5.0)
    reset = memory.update(away, (0.0, 0.0), stamp=0.5)
    assert reset.sample(np.array([[2.0, 0.0]]))[VALID, 0] == 0.0


def test_map_memory_remembers_nu_where_the_last_map_to_see_a_cell_gave_it():
    world = lambda x, y: np.full_like(x, 0.8, np.float32)
    low = lambda x, y: np.full_like(x, 0.3, np.float32)
    memory = MapMemory(size_m=8.0, resolution=0.1, keep_s=5.0)
    ahead, behind = np.array([[2.0, 0.0]]), np.array([[-2.0, 0.0]])
    first = image_message(world, Pose3())
    first.nu = image_message(low, Pose3()).mu
    seen = memory.update(map_from_message(first), (0.0, 0.0), stamp=0.0)
    assert seen.has_nu
    assert seen.sample(ahead)[NU_VALID, 0] == pytest.approx(1.0) and seen.sample(ahead)[NU, 0] == pytest.approx(0.3)
    # Turned away, with a map without nu: what left the view keeps its nu, what the new map saw has none.
    kept = memory.update(map_from_message(image_message(world, Pose3(yaw=math.pi))), (0.0, 0.0), stamp=1.0)
    assert kept.has_nu and kept.sample(ahead)[NU, 0] == pytest.approx(0.3)
    assert kept.sample(behind)[VALID, 0] == pytest.approx(1.0) and kept.sample(behind)[NU_VALID, 0] == 0.0
    # Seen again without nu: no longer known there.
    again = memory.update(map_from_message(image_message(world, Pose3())), (0.0, 0.0), stamp=2.0)
    assert not again.has_nu and again.sample(ahead)[NU_VALID, 0] == 0.0


def test_smoothing_and_noise_interpolation_matrices():
    from scipy.signal import savgol_filter

    from services.controller.optimizer import _interpolation_matrix, _savgol_matrix

    x = np.random.default_rng(0).normal(size=30)
    np.testing.assert_allclose(_savgol_matrix(30, 9, 2) @ x, savgol_filter(x, 9, 2, mode="interp"), atol=1e-9)
    assert _savgol_matrix(30, 0, 2) is None
    W = _interpolation_matrix(30, 3)
    knots = np.arange(W.shape[0], dtype=float) * 3
    np.testing.assert_allclose(knots @ W, np.minimum(np.arange(30), knots[-1]))  # linear between knots
