import casadi as ca
import numpy as np
import pytest
import torch

from common import geometry as g
from common import robot_model as rm
from common.config import ServiceSettings, load_settings, parse_overrides


def test_robot_model_forms_agree():
    rng = np.random.default_rng(1)
    states, controls = rng.normal(size=(64, 3)), rng.normal(size=(64, 2))
    mu, nu, dt = rng.uniform(0, 1, 64), rng.uniform(0, 1, 64), 0.1
    ref = rm.step_numpy(states, controls, mu, nu, dt)
    out_torch = rm.step_torch(torch.tensor(states), torch.tensor(controls), torch.tensor(mu), torch.tensor(nu), dt)
    np.testing.assert_allclose(out_torch.numpy(), ref, atol=1e-12)
    xs, us, m, n = ca.SX.sym("x", 3), ca.SX.sym("u", 2), ca.SX.sym("mu"), ca.SX.sym("nu")
    f = ca.Function("f", [xs, us, m, n], [rm.step_casadi(xs, us, m, n, dt)])
    for i in range(64):
        np.testing.assert_allclose(np.array(f(states[i], controls[i], mu[i], nu[i])).ravel(), ref[i], atol=1e-12)


def test_the_crab_angle_agrees_in_numpy_and_casadi():
    rng = np.random.default_rng(2)
    states, controls = rng.normal(size=(64, 3)), rng.normal(size=(64, 2))
    mu, nu, crab, dt = rng.uniform(0, 1, 64), rng.uniform(0, 1, 64), rng.uniform(-0.6, 0.6, 64), 0.1
    ref = rm.step_numpy(states, controls, mu, nu, dt, crab)
    xs, us, m, n, b = ca.SX.sym("x", 3), ca.SX.sym("u", 2), ca.SX.sym("mu"), ca.SX.sym("nu"), ca.SX.sym("b")
    f = ca.Function("f", [xs, us, m, n, b], [rm.step_casadi(xs, us, m, n, dt, b)])
    for i in range(64):
        np.testing.assert_allclose(np.array(f(states[i], controls[i], mu[i], nu[i], crab[i])).ravel(), ref[i],
                                   atol=1e-12)


def test_a_crabbing_robot_slides_to_the_same_side_either_way():
    """Heading +x with a crab angle of -0.3 (sliding to its right, -y), forward and in reverse."""
    ahead = rm.step_numpy(np.zeros(3), np.array([1.0, 0.0]), 0.5, 1.0, 1.0, -0.3)
    back = rm.step_numpy(np.zeros(3), np.array([-1.0, 0.0]), 0.5, 1.0, 1.0, -0.3)
    np.testing.assert_allclose(ahead, [0.5 * np.cos(0.3), -0.5 * np.sin(0.3), 0.0], atol=1e-12)
    np.testing.assert_allclose(back, [-0.5 * np.cos(0.3), -0.5 * np.sin(0.3), 0.0], atol=1e-12)
    assert np.hypot(*ahead[:2]) == pytest.approx(0.5)  # mu is the speed along the course


def test_model_semantics_stuck_and_free():
    s = rm.rollout_numpy(np.zeros(3), np.tile([1.0, 0.0], (10, 1)), mu=1.0, nu=1.0, dt=0.1)
    np.testing.assert_allclose(s[-1], [1.0, 0.0, 0.0], atol=1e-12)
    s = rm.rollout_numpy(np.zeros(3), np.tile([1.0, 1.0], (10, 1)), mu=0.0, nu=0.0, dt=0.1)
    np.testing.assert_allclose(s[-1], 0.0, atol=1e-12)


def test_wrap_angle_range():
    a = rm.wrap_angle(np.linspace(-20, 20, 1001))
    assert a.min() >= -np.pi and a.max() < np.pi
    np.testing.assert_allclose(np.sin(a), np.sin(np.linspace(-20, 20, 1001)), atol=1e-9)


def _camera():
    return g.PinholeCamera.from_hfov(424, 240, np.deg2rad(69)), g.camera_mount(0.17, 0.37, np.deg2rad(20))


def test_camera_mount_looks_forward_and_down():
    cam, T_bc = _camera()
    optical_z_in_base = T_bc[:3, :3] @ [0, 0, 1.0]
    assert optical_z_in_base[0] > 0.9 and optical_z_in_base[2] < -0.3
    optical_y_in_base = T_bc[:3, :3] @ [0, 1.0, 0]
    assert optical_y_in_base[2] < -0.9  # image "down" is mostly world down


def test_ground_projection_round_trip():
    cam, T_bc = _camera()
    T_wb = g.pose_to_matrix(3.0, -2.0, 0.7)
    uv = np.stack(np.meshgrid(np.arange(0, 424, 37.0), np.arange(130, 240, 11.0)), axis=-1)
    pts, hit = g.pixels_to_ground(uv, cam, T_wb, T_bc)
    assert hit.all()
    np.testing.assert_allclose(pts[..., 2], 0.0, atol=1e-9)
    back, visible = g.world_to_pixels(pts, cam, T_wb, T_bc)
    assert visible.all()
    np.testing.assert_allclose(back, uv, atol=1e-6)


def test_points_behind_camera_are_not_visible():
    cam, T_bc = _camera()
    _, visible = g.world_to_pixels(np.array([[-2.0, 0.0, 0.0]]), cam, np.eye(4), T_bc)
    assert not visible.any()


def test_scaled_camera_keeps_rays():
    cam = g.PinholeCamera(1487.0, 1471.0, 625.0, 376.0, 1280, 720)
    small = cam.scaled(424, 240)
    p = np.array([[0.3, -0.2, 4.0]])
    uv_big, _ = cam.project(p)
    uv_small, _ = small.project(p)
    np.testing.assert_allclose((uv_small + 0.5) * [1280 / 424, 720 / 240] - 0.5, uv_big, atol=1e-9)


def test_bilinear_matches_plane_and_fills_outside():
    img = np.add.outer(np.arange(10.0) * 2, np.arange(20.0))  # value = 2v + u
    u, v = np.array([0.0, 3.25, 18.5, -0.1, 19.0]), np.array([0.0, 4.5, 8.75, 2.0, 9.0])
    out = g.bilinear(img, u, v, fill=-1.0)
    np.testing.assert_allclose(out, [0.0, 3.25 + 9.0, 18.5 + 17.5, -1.0, 37.0])


def test_se2_helpers_invert():
    a = np.array([1.0, 2.0, 0.5])
    np.testing.assert_allclose(g.se2_compose(a, g.se2_inverse(a)), 0.0, atol=1e-12)
    T = g.pose_to_matrix(1.0, 2.0, 0.3, z=0.5, roll=0.1, pitch=-0.2)
    np.testing.assert_allclose(T @ g.se3_inverse(T), np.eye(4), atol=1e-12)


class _Demo(ServiceSettings):
    samples: int = 10
    weights: dict[str, float] = {"goal": 1.0}


def test_settings_precedence_profile_env_cli(tmp_path, monkeypatch):
    profile = tmp_path / "p.yaml"
    profile.write_text("robot: r7\nzenoh: {connect: ['tcp/127.0.0.1:1']}\ndemo: {samples: 20}\n")
    assert load_settings(_Demo, "demo", profile).samples == 20
    monkeypatch.setenv("WAYFAST_DEMO_SAMPLES", "30")
    s = load_settings(_Demo, "demo", profile)
    assert s.samples == 30 and s.robot == "r7" and s.zenoh.connect == ["tcp/127.0.0.1:1"]
    s = load_settings(_Demo, "demo", profile, ["samples=40", "zenoh.listen=[tcp/127.0.0.1:2]"])
    assert s.samples == 40 and s.zenoh.listen == ["tcp/127.0.0.1:2"]


def test_settings_reject_unknown_fields_and_bad_overrides(tmp_path):
    profile = tmp_path / "p.yaml"
    profile.write_text("demo: {sampels: 20}\n")
    with pytest.raises(Exception, match="sampels"):
        load_settings(_Demo, "demo", profile)
    with pytest.raises(ValueError):
        parse_overrides(["novalue"])
    with pytest.raises(FileNotFoundError):
        load_settings(_Demo, "demo", "no-such-profile")


def test_shipped_profiles_load():
    from common.session import zenoh_config

    for name in ("sim", "robot", "laptop"):
        s = load_settings(ServiceSettings, "router", name)
        assert s.zenoh.mode == "router" and s.zenoh.listen
    link = load_settings(ServiceSettings, "router", "laptop").zenoh  # the laptop's link to the robot
    assert zenoh_config(link).get_json("transport/link/tx/lease") == "4000" and link.connect
    gateway = load_settings(ServiceSettings, "recorder", "laptop").zenoh  # any laptop service but the router
    assert gateway.mode == "client" and gateway.connect == link.listen
