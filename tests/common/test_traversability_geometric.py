"""Geometric and blind baselines on an analytic scene and on real ORFD frames."""
import numpy as np
import pytest
from perception_scenes import CAMERA, ORFD, T_BASE_CAMERA, load_orfd, orfd_stamps, render_box_scene

from common.geometry import PinholeCamera, camera_mount, rot_x, se3, transform_points
from common.traversability.geometric import GeometricParams, blind_mu, geometric_mu
from common.traversability.models import BlindModel, GeometricModel, check_model, to_network_size

PARAMS = GeometricParams()


D435_ON_TERRASENTIA = (PinholeCamera.from_hfov(424, 240, np.radians(69.0)), camera_mount(0.17, 0.37, 0.4))


@pytest.mark.parametrize("camera,T", [(CAMERA, T_BASE_CAMERA), D435_ON_TERRASENTIA], ids=["wide", "d435"])
def test_box_above_the_step_is_blocked_and_open_ground_is_free(camera, T):
    depth, on_box = render_box_scene(camera, T)
    mu, plane = geometric_mu(depth, camera, T, PARAMS)
    assert plane.fitted and abs(plane.offset) < 0.01 and plane.normal[2] > 0.999
    points = transform_points(T, camera.backproject(depth))
    high = on_box & (points[..., 2] > PARAMS.step_height + 0.02)
    assert high.sum() > 500 and mu[high].max() == 0.0
    # Open ground in range, away from the box's silhouette (two pixels), is all free.
    grown = on_box.copy()
    for axis in (0, 1):
        for shift in (-2, -1, 1, 2):
            grown |= np.roll(on_box, shift, axis=axis)
    ground = ~grown & (depth > 0) & (np.hypot(points[..., 0], points[..., 1]) < PARAMS.max_range - 0.2)
    assert ground.sum() > 20000 and mu[ground].min() == 1.0
    assert mu.dtype == np.float32 and set(np.unique(mu)) <= {0.0, 1.0}


def test_ground_plane_fit_follows_a_mount_that_differs_from_the_extrinsics():
    # The camera is really 0.1 m lower and rolled 3 degrees: the fitted plane absorbs that, so the
    # ground stays free and the box stays blocked.
    true_T = se3(rot_x(np.radians(3.0)), (0, 0, 0)) @ camera_mount(0.2, 0.4, np.radians(15.0))
    depth, on_box = render_box_scene(T_base_camera=true_T)
    mu, plane = geometric_mu(depth, CAMERA, T_BASE_CAMERA, PARAMS)
    assert plane.fitted and abs(plane.offset + 0.1) < 0.03
    free_ground = ~on_box & (depth > 0) & (depth < 2.5)
    assert mu[free_ground].mean() > 0.98
    true_height = transform_points(true_T, CAMERA.backproject(depth))[..., 2]
    high = on_box & (true_height > PARAMS.step_height + 0.05)
    assert high.sum() > 500 and mu[high].mean() < 0.02


def test_no_depth_and_out_of_range_are_not_traversable():
    depth, _ = render_box_scene()
    depth[150:170, 100:200] = 0.0
    mu, _ = geometric_mu(depth, CAMERA, T_BASE_CAMERA, GeometricParams(max_range=4.0))
    assert mu[150:170, 100:200].max() == 0.0
    points = transform_points(T_BASE_CAMERA, CAMERA.backproject(depth))
    far = (depth > 0) & (np.hypot(points[..., 0], points[..., 1]) > 4.0)
    assert far.any() and mu[far].max() == 0.0


def test_a_depth_step_the_plane_cannot_explain_is_a_discontinuity():
    depth, on_box = render_box_scene(box=(np.array([3.0, -0.4, 0.0]), np.array([3.6, 0.4, 0.1])))
    # A 10 cm box is below the step height; only its far edge (a depth jump to the ground behind) is blocked.
    mu, _ = geometric_mu(depth, CAMERA, T_BASE_CAMERA, PARAMS)
    top = np.argmax(on_box, axis=0)
    cols = np.where(on_box.any(axis=0))[0][5:-5]
    assert mu[top[cols], cols].mean() < 0.2
    assert mu[on_box].mean() > 0.5


def test_blind_sees_ground_below_the_horizon_within_range():
    mu = blind_mu(CAMERA, T_BASE_CAMERA, 8.0)
    assert mu[0].max() == 0.0 and mu[-1].min() == 1.0
    depth, _ = render_box_scene()
    blind = BlindModel(8.0).predict(np.zeros((240, 424, 3), np.uint8), depth, CAMERA, T_BASE_CAMERA)
    np.testing.assert_array_equal(blind.mu, mu)  # the box is invisible to it
    assert check_model(BlindModel()) >= 0 and check_model(GeometricModel()) >= 0


# ---------------------------------------------------------------- real frames
needs_orfd = pytest.mark.skipif(not (ORFD / "image_data").is_dir(), reason="shared/data/real/orfd not present")
# Regions on the 424x240 image of the first ORFD frame (rows, cols), picked by eye and checked
# against the dataset's labeled panel: the poplar trunks right of the road (20-30 m away, 0.7-2.2 m
# above the road plane) and the road surface 6-11 m ahead (inside the green freespace label).
# Criterion: mean mu < 0.1 over the trunks, > 0.9 over the road; the trunk pixels are measured and in
# range, so their low rating comes from the height test, not from missing depth or range.
TRUNKS = (slice(60, 95), slice(280, 410))
ROAD_AHEAD = (slice(150, 230), slice(60, 160))
LONG_RANGE = GeometricParams(max_range=30.0, step_height=0.3)  # a car: 30 m of view, 0.3 m kerb


@needs_orfd
@pytest.mark.parametrize("stamp", orfd_stamps()[:1] + orfd_stamps()[-1:])
def test_geometric_rates_trunks_low_and_road_high_on_orfd(stamp):
    rgb, depth, camera, T = load_orfd(stamp)
    pred = GeometricModel(LONG_RANGE).predict(rgb, depth, camera, T)
    assert pred.mu.shape == (240, 424) and np.isfinite(pred.mu).all()
    _, small_depth, small_cam = to_network_size(rgb, depth, camera)
    points = transform_points(T, small_cam.backproject(small_depth))[TRUNKS]
    measured = (small_depth[TRUNKS] > 0) & (np.hypot(points[..., 0], points[..., 1]) <= LONG_RANGE.max_range)
    assert measured.mean() > 0.8
    assert pred.mu[TRUNKS].mean() < 0.1, "tree trunks should be obstacles"
    assert pred.mu[ROAD_AHEAD].mean() > 0.9, "the road ahead should be free"


@needs_orfd
def test_every_model_gives_finite_maps_on_all_orfd_frames():
    from common.traversability import checkpoint as ckpt
    from common.traversability.models import TravNetModel
    from common.traversability.travnet import TravNet
    import torch
    torch.manual_seed(0)
    models = [GeometricModel(), BlindModel(), TravNetModel.from_bytes(ckpt.to_bytes(TravNet("rgbd")))]
    for stamp in orfd_stamps():
        rgb, depth, camera, T = load_orfd(stamp)
        assert depth.max() > 20 and (depth == 0).mean() > 0.05  # 1/256 m units, with holes
        _, small_depth, small_cam = to_network_size(rgb, depth, camera)
        assert (small_depth == 0).mean() > 0.05  # holes stay holes after resizing
        for model in models:
            pred = model.predict(rgb, depth, camera, T)
            assert pred.mu.shape == (240, 424) and np.isfinite(pred.mu).all(), model.name
            assert 0 <= pred.mu.min() and pred.mu.max() <= 1
        near_road = (slice(200, 236), slice(20, 200))
        assert GeometricModel(LONG_RANGE).predict(rgb, depth, camera, T).mu[near_road].mean() > 0.9
