"""Labels from a synthetic straight run over flat ground: geometry, occlusion, mu carried, collisions."""
import json

import numpy as np
import pytest

from common.geometry import pixels_to_ground, pose_to_matrix
from services.learner import dataset, recording
from services.learner.labels import Track, label_frame, split_tracks
from services.learner.settings import DatasetSettings, LabelSettings

from training_synthetic import Box, Patch, Scene, frame, ground_pixels, state, straight_run, write_recording


def ideal(**overrides) -> LabelSettings:
    """The synthetic tracks' mu is what the robot felt at each pose: an estimator with no lag."""
    return LabelSettings(**{"mu_lag_s": 0.0, **overrides})


def track_of(stamps, xs, mus):
    return Track.from_states([state(t, x, m, nu=min(1.0, 0.5 + m / 2)) for t, x, m in zip(stamps, xs, mus)])


def mu_patch(x):
    return 0.3 if 2.0 <= x < 3.0 else 1.0


@pytest.fixture
def run():
    return straight_run(mu_patch, duration=12.0)


def test_labels_land_on_the_path_footprint(run):
    scene = Scene()
    label = label_frame(frame(scene, 0.0, 0.0), track_of(*run), ideal(horizon_s=12.0))
    assert label is not None and label.mask.sum() > 200
    v, u = np.nonzero(label.mask)
    uv = np.stack([u, v], -1).astype(float)
    ground, hit = pixels_to_ground(uv, scene.camera, pose_to_matrix(0, 0, 0), scene.T_base_camera)
    assert hit.all()
    # Every labeled pixel sees ground inside the swept footprint (0.32 m wide, half a pixel of slack).
    slack = 0.03
    assert np.abs(ground[:, 1]).max() <= 0.16 + slack
    end_x = run[1][-1]
    assert ground[:, 0].min() >= 0.0 and ground[:, 0].max() <= end_x + 0.27 + slack
    # Points on the centre line project onto labeled pixels; points beside the path do not.
    (on_uv, on_vis), (off_uv, off_vis) = (ground_pixels(scene, [(x, 0.0) for x in (1.0, 1.5, 2.5, 3.5)], 0.0),
                                          ground_pixels(scene, [(x, 0.45) for x in (1.0, 1.5, 2.5, 3.5)], 0.0))
    assert on_vis.all() and off_vis.all()
    on = np.round(on_uv).astype(int)
    off = np.round(off_uv).astype(int)
    assert label.mask[on[:, 1], on[:, 0]].all()
    assert not label.mask[off[:, 1], off[:, 0]].any()


def test_mu_values_are_carried(run):
    scene = Scene()
    label = label_frame(frame(scene, 0.0, 0.0), track_of(*run), ideal(horizon_s=12.0))
    (uv, _vis) = ground_pixels(scene, [(1.2, 0.0), (2.5, 0.0), (3.6, 0.0)], 0.0)
    px = np.round(uv).astype(int)
    values = label.mu[px[:, 1], px[:, 0]]
    assert values[0] == pytest.approx(1.0, abs=0.05)
    assert values[1] == pytest.approx(0.3, abs=0.05)
    assert values[2] == pytest.approx(1.0, abs=0.05)
    nus = label.nu[px[:, 1], px[:, 0]]
    assert nus[1] == pytest.approx(0.65, abs=0.05)  # the synthetic run's nu = 0.5 + mu / 2


def test_an_estimate_that_lags_is_read_that_much_later():
    """An estimator that tells the traction of each place a second after the robot was there (one fit
    over its window) labels the ground past a low patch with the patch's mu, unless mu_lag_s says so."""
    scene = Scene()
    stamps, xs, mus = straight_run(mu_patch, duration=16.0)
    lagged = np.interp(stamps - 1.0, stamps, mus)  # 50 Hz states: mu as felt 1 s before
    track = track_of(stamps, xs, lagged)
    (uv, _vis) = ground_pixels(scene, [(2.5, 0.0), (3.4, 0.0)], 0.0)
    px = np.round(uv).astype(int)
    read_at_once = label_frame(frame(scene, 0.0, 0.0), track, ideal(horizon_s=14.0)).mu[px[:, 1], px[:, 0]]
    read_later = label_frame(frame(scene, 0.0, 0.0), track, ideal(horizon_s=14.0, mu_lag_s=1.0)).mu[px[:, 1], px[:, 0]]
    assert read_later[0] == pytest.approx(0.3, abs=0.05) and read_later[1] == pytest.approx(1.0, abs=0.05)
    assert read_at_once[1] < 0.8  # past the patch, the lagging estimate still says patch


def test_ground_reached_within_the_lag_of_the_track_end_is_not_labeled():
    """The robot reaches a low patch half a second before its recording ends; the estimate, a second
    behind, still says the ground before it. The poses of that last second have no estimate of their own,
    so the patch is not labeled (read with the last estimate, it would be labeled as firm ground)."""
    scene = Scene()
    stamps, xs, mus = straight_run(lambda x: 0.3 if x >= 3.75 else 1.0, duration=8.0)
    assert 7.4 < stamps[np.argmax(xs >= 3.75)] < 7.6
    track = track_of(stamps, xs, np.interp(stamps - 1.0, stamps, mus))
    (uv, vis) = ground_pixels(scene, [(2.0, 0.0), (3.95, 0.0)], 0.0)
    assert vis.all()
    px = np.round(uv).astype(int)
    label = label_frame(frame(scene, 0.0, 0.0), track, ideal(horizon_s=10.0, mu_lag_s=1.0))
    assert label.mask[px[0, 1], px[0, 0]] and label.mu[px[0, 1], px[0, 0]] == pytest.approx(1.0, abs=0.05)
    assert not label.mask[px[1, 1], px[1, 0]]
    assert label.future_s == pytest.approx(7.0, abs=0.05)


def test_horizon_limits_the_path(run):
    scene = Scene()
    label = label_frame(frame(scene, 0.0, 0.0), track_of(*run), ideal(horizon_s=2.0))
    v, u = np.nonzero(label.mask)
    ground, _ = pixels_to_ground(np.stack([u, v], -1).astype(float), scene.camera, pose_to_matrix(0, 0, 0),
                                 scene.T_base_camera)
    assert ground[:, 0].max() <= 1.0 + 0.27 + 0.03  # 2 s at 0.5 m/s, plus half the footprint


def test_hidden_path_is_not_labeled(run):
    # A mast camera sees the path behind a branch hanging above the robot's height: the ground
    # behind it is hidden, and the branch itself is outside the swept volume.
    branch = Box((0.7, -0.6, 0.6), (0.9, 0.6, 0.85))
    scene = Scene(mount=(0.17, 1.2, 0.5), boxes=[branch])
    clear = label_frame(frame(Scene(mount=(0.17, 1.2, 0.5)), 0.0, 0.0), track_of(*run), ideal(horizon_s=12.0))
    label = label_frame(frame(scene, 0.0, 0.0), track_of(*run), ideal(horizon_s=12.0))
    hidden = [(x, 0.0) for x in (1.8, 2.0, 2.2)]
    uv, vis = ground_pixels(scene, hidden, 0.0)
    px = np.round(uv).astype(int)
    # The geometry says these path points fall on the branch's pixels.
    rgb = frame(scene, 0.0, 0.0).rgb
    assert vis.all() and (rgb[px[:, 1], px[:, 0]] == branch.color).all()
    assert clear.mask[px[:, 1], px[:, 0]].all()
    assert not label.mask[px[:, 1], px[:, 0]].any()
    assert label.mask.sum() < clear.mask.sum()
    seen = [(3.2, 0.0)]  # seen above the branch: still labeled
    uv, _ = ground_pixels(scene, seen, 0.0)
    assert label.mask[int(round(uv[0, 1])), int(round(uv[0, 0]))]


def test_collision_face_gets_mu_near_zero_and_the_ground_at_its_foot_does_not():
    # The robot drives into a wall at x = 2.3 and stays stuck there (mu -> 0).
    wall_x = 2.3
    scene = Scene(boxes=[Box((wall_x, -1.5, 0.0), (wall_x + 0.2, 1.5, 1.0))])

    def mu_wall(x):
        return 0.0 if x >= wall_x - 0.27 - 0.02 else 1.0

    run = straight_run(mu_wall, duration=12.0)
    label = label_frame(frame(scene, 0.0, 0.0), track_of(*run), ideal(horizon_s=12.0))
    rgb = frame(scene, 0.0, 0.0).rgb
    wall_pixels = (rgb == (120, 60, 40)).all(-1)
    on_wall = label.mask & wall_pixels
    assert on_wall.sum() >= 5
    assert label.mu[on_wall].max() < 0.1
    # Ground before the wall keeps the mu it was driven with, up to the wall's foot, where the stuck
    # robot stood: the face stopped it, not the ground.
    uv, _ = ground_pixels(scene, [(1.0, 0.0), (wall_x - 0.1, 0.0)], 0.0)
    for u, v in np.round(uv).astype(int):
        assert label.mask[v, u]
        assert label.mu[v, u] == pytest.approx(1.0, abs=0.05)


def test_a_robot_stopped_with_no_face_before_it_labels_the_ground_it_sank_in():
    """The same stop as against the wall (mu -> 0 at x = 2.0), on open ground: nothing stands at the
    stopped robot's front edge in the frame, so the ground under its leading half held it and gets
    the low mu; its trailing half stands on the ground it drove over to get there. (Without spreading:
    the next test spreads that label over the ground that looks the same.)"""
    scene = Scene()
    run = straight_run(lambda x: 0.0 if x >= 2.0 else 1.0, duration=12.0)
    label = label_frame(frame(scene, 0.0, 0.0), track_of(*run), ideal(horizon_s=12.0, spread_radius_m=0))
    (uv, vis) = ground_pixels(scene, [(1.0, 0.0), (1.85, 0.0), (2.1, 0.0), (2.4, 0.0)], 0.0)
    (u0, v0), (u1, v1), (u2, v2), (u3, v3) = np.round(uv).astype(int)
    assert vis.all() and label.mask[v0, u0] and label.mask[v1, u1] and label.mask[v2, u2]
    assert label.mu[v0, u0] == pytest.approx(1.0, abs=0.05)  # driven over before it sank
    assert label.mu[v1, u1] == pytest.approx(1.0, abs=0.05)  # under its trailing half: driven over too
    assert label.mu[v2, u2] < 0.2  # under its leading half, where it sank
    assert not label.mask[v3, u3]  # beyond its front edge: never driven
    # A low estimate where the robot stood still from the start is not ground that held it.
    standing = straight_run(lambda x: 0.0, duration=12.0)
    label = label_frame(frame(scene, 0.0, 0.0), track_of(*standing), ideal(horizon_s=12.0))
    assert label is None or not label.mask.any()


def test_a_held_robots_ground_label_spreads_over_the_drift_it_saw_and_no_further():
    """A drift (a white patch from x = 2 to 6, y within 1.5) holds the robot at its edge. The frame
    taken on the approach sees the drift: its pixels within spread_radius_m (2 m) of where the robot
    was held get the held mu; the grass around it, the drift beyond the radius and, with spreading off,
    the drift beside the robot's strip stay unlabelled."""
    scene = Scene(width=212, height=120, patches=[Patch((2.0, -1.5), (6.0, 1.5))])
    run = straight_run(lambda x: 0.0 if x >= 2.0 else 1.0, duration=12.0)
    shot = frame(scene, 0.0, 0.0)
    held_x = float(run[1][-1])
    near = [(held_x + 0.5, 0.5), (held_x + 1.0, -0.8), (held_x + 1.6, 0.0)]
    far = [(held_x + 2.4, 0.0)]  # the drift beyond the 2 m radius
    grass = [(held_x + 0.8, 1.7), (1.5, -0.6)]
    (uv, vis) = ground_pixels(scene, near + far + grass, 0.0)
    assert vis.all()
    uv = np.round(uv).astype(int)
    spread = label_frame(shot, track_of(*run), ideal(horizon_s=12.0, spread_radius_m=2.0))
    alone = label_frame(shot, track_of(*run), ideal(horizon_s=12.0, spread_radius_m=0))
    for u, v in uv[:3]:
        assert spread.mask[v, u] and spread.mu[v, u] < 0.1
        assert not alone.mask[v, u]
    for u, v in uv[3:]:
        assert not spread.mask[v, u]
    # the labels the robot drove over are as without spreading
    assert (spread.mu[alone.mask] == alone.mu[alone.mask]).all()


def test_a_held_robots_label_does_not_spread_over_ground_it_drove_firm():
    """Held where the ground looks the same as the firm ground it came over (a plain field): the
    segment is mostly labelled firm, so the held label stays under the robot."""
    scene = Scene(width=212, height=120, patches=[Patch((-5.0, -5.0), (20.0, 5.0), (80, 160, 70))])
    run = straight_run(lambda x: 0.0 if x >= 2.0 else 1.0, duration=12.0)
    shot = frame(scene, 0.0, 0.0)
    spread = label_frame(shot, track_of(*run), ideal(horizon_s=12.0, spread_radius_m=3.0))
    alone = label_frame(shot, track_of(*run), ideal(horizon_s=12.0, spread_radius_m=0))
    assert (spread.mask == alone.mask).all() and (spread.mu == alone.mu).all()
    assert (alone.mask & (alone.mu < 0.2)).sum() > 20  # it was held there all the same


def test_an_estimate_that_dips_while_the_robot_crawls_on_is_no_stop():
    """Snow at 0.28 whose estimate dips to 0.15 for 3 s while the robot crawls on at 0.14 m/s: the
    ground there keeps the mu of the poses that were not stuck (with the dip's, it would read 0.18)."""
    scene = Scene()
    stamps, xs, mus = straight_run(lambda x: 0.28 if x >= 1.5 else 1.0, duration=14.0)
    mus = np.where((xs >= 1.8) & (xs < 2.2), 0.15, mus)
    label = label_frame(frame(scene, 0.0, 0.0), track_of(stamps, xs, mus), ideal(horizon_s=14.0))
    uv, _ = ground_pixels(scene, [(2.0, 0.0)], 0.0)
    u, v = np.round(uv[0]).astype(int)
    assert label.mask[v, u] and label.mu[v, u] == pytest.approx(0.28, abs=0.03)


def test_no_label_without_pose_or_future(run):
    scene = Scene()
    track = track_of(*run)
    assert label_frame(frame(scene, 30.0, 0.0), track, ideal()) is None  # after the track
    assert label_frame(frame(scene, 11.8, 5.0), track, ideal(min_future_s=1.0)) is None


def test_tracks_split_at_a_reset():
    states = [(int(t * 1e9), state(t, 0.5 * t, 1.0)) for t in np.arange(0, 5, 0.02)]
    states += [(int((5 + t) * 1e9), state(t, 10 + 0.5 * t, 1.0)) for t in np.arange(0, 5, 0.02)]  # clock back to 0
    tracks = split_tracks(states, max_jump_m=1.0)
    assert len(tracks) == 2
    assert tracks[1].x[0] == pytest.approx(10.0)


def test_dataset_build_from_mcap(tmp_path):
    scene = Scene(width=96, height=64)
    path = tmp_path / "run-a.mcap"
    write_recording(path, scene, mu_patch, duration=8.0)
    frames, states = recording.load(path)
    assert len(frames) == 81 and len(states) == 401
    settings = DatasetSettings(min_labeled_pixels=10, preview_frames=4)
    manifest = dataset.build([path], tmp_path / "data", settings, progress=False)
    stamps = [e["stamp"] for e in manifest["frames"]]
    assert np.all(np.diff(stamps) >= 0.5 - 1e-6)  # 2 fps
    assert len(stamps) >= 10 and stamps[0] == 0.0
    assert manifest["mu_histogram"][1] > 0 and manifest["mu_histogram"][4] > 0  # the 0.3 patch and mu = 1
    first = dataset.read_frame(tmp_path / "data", manifest["frames"][0]["id"])
    assert first["rgb"].shape == (64, 96, 3) and first["mask"].sum() == manifest["frames"][0]["labeled_pixels"]
    assert (first["mu"][~first["mask"]] == 0).all()
    assert (tmp_path / "data" / "preview.png").stat().st_size > 1000
    on_disk = json.loads((tmp_path / "data" / "manifest.json").read_text())
    assert on_disk["frames"][0]["pose"]["x"] == pytest.approx(0.0)


def test_dataset_reads_the_gateway_recorder_layout(tmp_path):
    mcap_log = pytest.importorskip("services.gateway.mcap_log")
    from common.codec import encode, encoding_for

    scene = Scene(width=96, height=64)
    log = mcap_log.McapLog(tmp_path / "gw.mcap")
    stamps, xs, mus = straight_run(mu_patch, duration=4.0)
    for i, (t, x, m) in enumerate(zip(stamps, xs, mus)):
        msg = state(t, x, m)
        log.add("wayfast/wf1/state", encoding_for(type(msg)), encode(msg), int(t * 1e9))
        if i % 5 == 0:
            f = frame(scene, t, x)
            log.add("wayfast/wf1/sensors/rgbd", encoding_for(type(f)), encode(f), int(t * 1e9) + 1)
    log.close()
    frames, states = recording.load(tmp_path / "gw.mcap")
    assert len(frames) == 41 and len(states) == len(stamps)


def test_dataset_append_labels_only_new_recordings_and_names_unreadable_ones(tmp_path):
    mcap_log = pytest.importorskip("services.gateway.mcap_log")
    from common.codec import encode

    scene = Scene(width=96, height=64)
    a, b = tmp_path / "run-a.mcap", tmp_path / "run-b.mcap"
    write_recording(a, scene, mu_patch, duration=4.0)
    write_recording(b, scene, lambda x: 0.5, duration=4.0)
    old_format = tmp_path / "run-old.mcap"  # an earlier wire format: the payloads, under an encoding no longer read
    log = mcap_log.McapLog(old_format)
    for t, x, m in zip(*straight_run(mu_patch, duration=2.0)):
        log.add("wayfast/wf1/state", "application/msgpack;wayfast.State/0", encode(state(t, x, m)), int(t * 1e9))
    log.close()
    with pytest.raises(recording.RecordingError, match="none of its 101 messages decode"):
        recording.load(old_format)

    settings = DatasetSettings(min_labeled_pixels=10, preview_frames=0)
    data = tmp_path / "data"
    first = dataset.build([a], data, settings, progress=False)
    ids = [e["id"] for e in first["frames"]]
    grown = dataset.build([a, b, old_format], data, settings, progress=False, append=True)
    assert [e["id"] for e in grown["frames"][:len(ids)]] == ids  # run-a kept, not labeled again
    assert grown["recordings"] == ["run-a", "run-b"] and len(grown["frames"]) > len(ids)
    assert {e["id"].split("_")[0] for e in grown["frames"][len(ids):]} == {"001"}
    assert list(grown["unreadable"]) == ["run-old"]
    newest = dataset.read_frame(data, grown["frames"][-1]["id"])
    assert newest["mu"][newest["mask"]].mean() == pytest.approx(0.5, abs=0.01)  # run-b's label, under its own id
    with pytest.raises(ValueError, match="other settings"):
        dataset.build([b], data, settings.model_copy(update={"fps": 4.0}), progress=False, append=True)


def test_dataset_build_spreads_held_labels_when_asked(tmp_path):
    from deploy.cli import main

    scene = Scene(width=212, height=120, patches=[Patch((2.0, -1.5), (6.0, 1.5))])
    write_recording(tmp_path / "drift.mcap", scene, lambda x: 0.0 if x >= 2.0 else 1.0, duration=12.0, frame_hz=2.0)
    built = {}
    for radius in ("0", "2"):
        out = tmp_path / f"spread{radius}"
        assert main(["dataset", "build", str(tmp_path / "drift.mcap"), "-o", str(out), "--mu-lag", "0",
                     "--spread-radius", radius, "--quiet"]) == 0
        built[radius] = json.loads((out / "manifest.json").read_text())
    assert built["0"]["settings"]["labels"]["spread_radius_m"] == 0
    assert built["2"]["settings"]["labels"]["spread_radius_m"] == 2
    low = {r: m["mu_histogram"][0] for r, m in built.items()}
    assert low["2"] > 2 * low["0"] > 0  # the drift ahead, not only the strip the robot drove


def test_a_dataset_built_before_a_label_setting_existed_takes_its_default_when_appended_to(tmp_path):
    scene = Scene(width=96, height=64)
    a, b = tmp_path / "run-a.mcap", tmp_path / "run-b.mcap"
    write_recording(a, scene, mu_patch, duration=4.0)
    write_recording(b, scene, lambda x: 0.5, duration=4.0)
    settings = DatasetSettings(min_labeled_pixels=10, preview_frames=0)
    data = tmp_path / "data"
    dataset.build([a], data, settings, progress=False)
    manifest = json.loads((data / "manifest.json").read_text())
    for key in [k for k in manifest["settings"]["labels"] if k.startswith("spread_")]:
        del manifest["settings"]["labels"][key]  # as a dataset written before spreading was
    (data / "manifest.json").write_text(json.dumps(manifest))
    grown = dataset.build([b], data, settings, progress=False, append=True)
    assert grown["recordings"] == ["run-a", "run-b"]
    with pytest.raises(ValueError, match="other settings"):
        dataset.build([b], data, settings.model_copy(update={"labels": LabelSettings(spread_radius_m=3.0)}),
                      progress=False, append=True)
