"""ROS bags train TravNet: a drive exported as a rosbag2 (and as a ROS 1 bag) gives the dataset its own
recording gives, with the estimator re-run over the bag's GNSS, IMU and commands; a bag that cannot
give one is reported, never a traceback.

The drive (made once per session, no sim: about 2 s) is the estimator's synthetic streams (services/
estimator/synthetic.py: GNSS 10 Hz, IMU 100 Hz, commands 20 Hz, a traction patch of mu 0.4) with
camera frames ray-cast over flat ground (tests/learner/training_synthetic.py) at the true poses, and
the estimator's state as its node publishes it, all in the recorder's MCAP layout.
"""
import sys
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.convert.converter import convert as convert_bag
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosDurability
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from common.messages import (CameraInfo, Clock, CmdVel, GnssFix, GoalStatus, Header, Imu, Plan, RgbdFrame,
                             TraversabilityMap)
from common.ros2 import convert
from common.ros2.topics import Ros2Topics
from common.ros2.types import TYPESTORE, serialize
from deploy import bags
from deploy.cli import main
from deploy.export import DATUM_KEY, DEFAULT_DATUM
from services.estimator.estimator import TractionEstimator
from services.estimator.node import state_message
from services.estimator.settings import EstimatorSettings
from services.estimator.synthetic import Patch, drive
from services.learner import dataset
from services.learner.recording import RecordingWriter
from services.learner.settings import DatasetSettings, LabelSettings

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "learner"))  # the labels' synthetic scenes
from training_synthetic import Scene, render  # noqa: E402

T0 = 1000.0  # stamps of a sim that has run a while (a zero stamp reads as "none" in ROS tools)
DURATION_S = 12.0
FRAME_HZ = 4.0
FRAME_SIZE = (212, 120)  # half TravNet's: a quarter of the pixels to render, convert and label
RECEIVE_NS = 2_000_000  # log time = stamp + what the network took
SETTINGS = DatasetSettings(fps=2.0, preview_frames=0, labels=LabelSettings(horizon_s=4.0))
# The node publishes on its own timer, out of phase with the bag replay's 50 Hz (deploy/bags.py).
PUBLISH_PHASE_S = 0.007


def command(t: float) -> tuple[float, float]:
    """Straight on at 0.8 m/s with gentle turns, so the camera keeps seeing the path ahead."""
    return 0.8, 0.15 * np.sin(0.4 * t)


def write_drive(path: Path) -> None:
    streams = drive(DURATION_S, [Patch(0.0, 1.0, 1.0), Patch(4.0, 0.4, 0.8), Patch(8.0, 1.0, 1.0)],
                    command=command, seed=3, imu_hz=50.0)
    scene = Scene(*FRAME_SIZE)
    cam = scene.camera
    camera = CameraInfo(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=cam.width, height=cam.height)
    core = TractionEstimator(EstimatorSettings())
    next_state, next_frame, seq = PUBLISH_PHASE_S, 0.0, 0
    with RecordingWriter(path) as rec:
        def put(key, msg, t):
            nonlocal seq
            seq += 1
            msg.header.stamp, msg.header.seq = T0 + t, seq
            rec.add(key, msg, int(round((T0 + t) * 1e9)) + RECEIVE_NS)

        for t, kind, sample in streams.events():
            while next_state <= t:
                put("state", state_message(core.snapshot(T0 + next_state)), next_state)
                next_state += 0.02
            while next_frame <= t:
                (x, y, yaw), _, _ = streams.truth_at(next_frame)
                rgb, depth = render(scene, x, y, yaw)
                put("sensors/rgbd", RgbdFrame(rgb=rgb, depth=depth, camera=camera, T_base_camera=scene.T_base_camera),
                    next_frame)
                put("clock", Clock(time=T0 + next_frame), next_frame)
                next_frame += 1.0 / FRAME_HZ
            if kind == "cmd":
                _, v, omega = sample
                core.add_command(T0 + t, v, omega, now=T0 + t)
                put("cmd_vel", CmdVel(v=v, omega=omega), t)
            elif kind == "imu":
                _, gyro, roll, pitch, compass = sample
                core.add_imu(T0 + t, gyro, roll, pitch, compass, now=T0 + t)
                put("sensors/imu", Imu(angular_velocity=gyro, linear_acceleration=np.array([0.0, 0.0, 9.81]),
                                       roll=roll, pitch=pitch, compass_yaw=compass), t)
            else:
                _, xy, var = sample
                position, covariance = np.r_[xy, 0.0], np.diag([var, var, 4 * var])
                core.add_gnss(T0 + t, position, covariance, now=T0 + t)
                put("sensors/gnss", GnssFix(position=position, covariance=covariance), t)
        # what the rest of the stack adds to a recording, for the exporter
        put("plan", Plan(trajectory=np.zeros((5, 3), np.float32), controls=np.zeros((5, 2), np.float32),
                         rollouts=np.zeros((2, 5, 3), np.float32), rollout_costs=np.zeros(2, np.float32)), 1.0)
        put("goal/status", GoalStatus(status="active", goal_x=10.0, goal_y=0.0, distance=9.0), 1.0)
        put("traversability", TraversabilityMap(kind="image", mu=np.ones((24, 42), np.float32), camera=camera,
                                                source_stamp=T0 + 1.0), 1.0)
        put("traversability", TraversabilityMap(kind="bev", mu=np.ones((20, 30), np.float32), source_stamp=T0 + 1.0),
            1.0)


@pytest.fixture(scope="session")
def drive_files(tmp_path_factory):
    """(our recording, its rosbag2 export, the same drive as a ROS 1 bag)."""
    folder = tmp_path_factory.mktemp("drive")
    mcap = folder / "drive.mcap"
    write_drive(mcap)
    bag2 = folder / "drive_ros2"
    assert main(["export", "rosbag2", str(mcap), "-o", str(bag2), "--quiet"]) == 0
    bag1 = folder / "drive.bag"
    convert_bag([bag2], bag1, "sqlite3", 8, None, "file", None, get_typestore(Stores.ROS1_NOETIC), [], [], [], [])
    return mcap, bag2, bag1


@pytest.fixture(scope="session")
def datasets(drive_files, tmp_path_factory):
    """The manifests and folders built from each of drive_files."""
    out = []
    for source in drive_files:
        folder = tmp_path_factory.mktemp(f"data_{source.stem}")
        load = partial(bags.load_any, progress=False, frame_size=FRAME_SIZE)
        out.append((dataset.build([source], folder, SETTINGS, progress=False, load=load), folder))
    return out


def compare(a: tuple[dict, Path], b: tuple[dict, Path]) -> dict:
    """Frames matched by stamp: how many of a's b has, and mean |mu a - mu b| over pixels both label."""
    (manifest_a, folder_a), (manifest_b, folder_b) = a, b
    by_stamp = {round(e["stamp"], 3): e["id"] for e in manifest_b["frames"]}
    diffs, overlap, matched = [], [], 0
    for entry in manifest_a["frames"]:
        other = by_stamp.get(round(entry["stamp"], 3))
        if other is None:
            continue
        matched += 1
        la, lb = dataset.read_frame(folder_a, entry["id"]), dataset.read_frame(folder_b, other)
        both = la["mask"] & lb["mask"]
        overlap.append(both.sum() / max(1, (la["mask"] | lb["mask"]).sum()))
        diffs.append(np.abs(la["mu"][both] - lb["mu"][both]))
    return {"frames": (len(manifest_a["frames"]), len(manifest_b["frames"]), matched),
            "mean_abs_mu": float(np.concatenate(diffs).mean()), "mask_iou": float(np.mean(overlap))}


def test_the_export_is_a_standard_rosbag2(drive_files, tmp_path):
    mcap, bag2, _ = drive_files
    topics = Ros2Topics()
    with AnyReader([bag2]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        latched = {c.topic for c in reader.connections
                   if any(q.durability == QosDurability.TRANSIENT_LOCAL for q in c.ext.offered_qos_profiles)}
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert types == {topics.gnss: "sensor_msgs/msg/NavSatFix", topics.imu: "sensor_msgs/msg/Imu",
                     topics.color: "sensor_msgs/msg/Image", topics.depth: "sensor_msgs/msg/Image",
                     topics.camera_info: "sensor_msgs/msg/CameraInfo", topics.tf_static: "tf2_msgs/msg/TFMessage",
                     topics.cmd_vel: "geometry_msgs/msg/Twist", topics.odom_out: "nav_msgs/msg/Odometry",
                     topics.clock: "rosgraph_msgs/msg/Clock", topics.plan: "nav_msgs/msg/Path",
                     topics.goal_status: "diagnostic_msgs/msg/DiagnosticStatus",
                     topics.traversability_image: "sensor_msgs/msg/Image",
                     topics.traversability_grid: "nav_msgs/msg/OccupancyGrid"}
    assert latched == {topics.tf_static} and counts[topics.tf_static] == 1
    assert counts[topics.color] == counts[topics.depth] == counts[topics.camera_info] == DURATION_S * FRAME_HZ + 1
    metadata = yaml.safe_load((bag2 / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["storage_identifier"] == "mcap" and metadata["version"] == 9
    assert metadata["custom_data"][DATUM_KEY] == ",".join(map(str, DEFAULT_DATUM))
    storage = bag2 / metadata["relative_file_paths"][0]
    assert bags.bag_source(storage) == bag2
    # told apart from our recordings (MCAP files too) by content where no metadata.yaml is beside it
    alone = tmp_path / "alone.mcap"
    alone.write_bytes(storage.read_bytes())
    assert bags.bag_source(alone) == alone and bags.bag_source(mcap) is None
    assert main(["export", "rosbag2", str(mcap), "-o", str(bag2), "--quiet"]) == 2  # never over a bag
    not_ours = tmp_path / "notes.mcap"
    not_ours.write_text("no recording")
    assert main(["export", "rosbag2", str(not_ours), "-o", str(tmp_path / "out"), "--quiet"]) == 1


def test_the_bags_give_the_recordings_dataset(datasets):
    (ours, _), (ros2, _), (ros1, _) = datasets
    assert not ours["unreadable"] and not ros2["unreadable"] and not ros1["unreadable"]
    # The recorded state and the replay's are the same estimator over the same inputs, but the
    # replay's fixes went through lat/lon about another datum (its first fix; the labels only see the
    # shift through the swept grid's cells), the commands and stamps through ROS time, and it takes
    # the state in another phase of the 50 Hz publish timer. Measured (2026-12-24, with each path ending
    # labels.mu_lag_s before its track): 20 frames each, all matched; mean |mu difference| 0.0106 over
    # pixels both label (0.0099 when the last poses took the last estimate), mask IoU 0.985. Bounds: a
    # tenth of the frames, 0.015 in mu (the labels' own noise: the estimator's mu error p50 is 0.015)
    # and IoU 0.95.
    figures = compare(datasets[0], datasets[1])
    print("recording vs rosbag2:", figures)
    n_ours, n_bag, matched = figures["frames"]
    assert n_ours >= 15 and abs(n_bag - n_ours) <= 0.1 * n_ours and matched >= 0.9 * n_ours
    assert figures["mean_abs_mu"] < 0.015 and figures["mask_iou"] > 0.95
    mud = [e["mu_mean"] for e in ros2["frames"] if T0 + 2.0 < e["stamp"] < T0 + 6.0]
    assert mud and min(mud) < 0.7  # the labels see the patch ahead
    # The ROS 1 bag holds the same messages as the rosbag2 (CameraInfo's K, Header's seq, ...).
    figures = compare(datasets[1], datasets[2])
    print("rosbag2 vs ROS 1 bag:", figures)
    assert figures["frames"][0] == figures["frames"][1] == figures["frames"][2]
    assert figures["mean_abs_mu"] < 1e-6 and figures["mask_iou"] == 1.0


def test_a_sqlite3_rosbag2_reads_as_the_mcap_one(drive_files, tmp_path):
    _, bag2, _ = drive_files
    sqlite = tmp_path / "drive_sqlite"
    convert_bag([bag2], sqlite, "sqlite3", 8, None, "file", None, None, [], [], [], [])
    (frames_a, states_a), (frames_b, states_b) = (bags.load_bag(b, progress=False, frame_size=FRAME_SIZE)
                                                  for b in (bag2, sqlite / "drive_sqlite.db3"))
    assert [f.stamp for _, f in frames_a] == [f.stamp for _, f in frames_b]
    assert [(s.stamp, s.mu, s.pose.x) for _, s in states_a] == [(s.stamp, s.mu, s.pose.x) for _, s in states_b]


def test_dataset_build_reads_bags_and_names_their_topics(drive_files, tmp_path, capsys):
    _, bag2, _ = drive_files
    topics_file = tmp_path / "topics.yaml"
    topics_file.write_text("gnss: /fix\n")
    assert main(["dataset", "build", str(bag2), "-o", str(tmp_path / "data"), "--quiet", "--topics", str(topics_file)]) == 1
    said = capsys.readouterr().out
    assert "no gnss topic /fix (sensor_msgs/msg/NavSatFix); NavSatFix is on /gnss/fix" in said
    assert "Traceback" not in said
    topics_file.write_text("gnss: /fix\nimu_topic: /imu\n")
    assert main(["dataset", "build", str(bag2), "-o", str(tmp_path / "data"), "--topics", str(topics_file)]) == 2
    assert "imu_topic: Extra inputs are not permitted" in capsys.readouterr().out


def test_topics_come_from_a_file_or_a_profile(tmp_path):
    plain = tmp_path / "topics.yaml"
    plain.write_text("gnss: /fix\ncolor_type: sensor_msgs/msg/CompressedImage\n")
    assert Ros2Topics.resolve(plain).gnss == "/fix" and Ros2Topics.resolve(plain).imu == "/imu/data"
    profile = tmp_path / "robot-ros2.yaml"
    profile.write_text("robot: wf1\nros2:\n  topics: {cmd_vel: /base/cmd_vel}\n")
    assert Ros2Topics.resolve(profile).cmd_vel == "/base/cmd_vel"
    assert Ros2Topics.resolve(None) == Ros2Topics()
    with pytest.raises(ValueError, match="profile sim has no ros2"):
        Ros2Topics.resolve("sim")
    with pytest.raises(ValueError, match="neither a YAML file nor a profile name"):
        Ros2Topics.resolve("no-such-profile")
    plain.write_text("cmd_vel_type: geometry_msgs/msg/Wrench\n")
    with pytest.raises(ValueError, match="cmd_vel_type: Input should be"):
        Ros2Topics.resolve(plain)


def write_bag(path: Path, messages: list[tuple[str, str, bytes]]) -> None:
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {}
        for i, (topic, ros_type, data) in enumerate(messages):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, ros_type, typestore=TYPESTORE)
            writer.write(connections[topic], int((T0 + 0.01 * i) * 1e9), data)


def imu_bytes(t: float) -> bytes:
    imu = Imu(header=Header(stamp=t), angular_velocity=np.zeros(3), linear_acceleration=np.zeros(3), roll=0.0,
              pitch=0.0, compass_yaw=0.3)
    return serialize(convert.ros_imu_from_imu(imu), "sensor_msgs/msg/Imu")


def fix_bytes(t: float) -> bytes:
    fix = GnssFix(header=Header(stamp=t), position=np.zeros(3), covariance=np.eye(3) * 0.01)
    return serialize(convert.navsatfix_from_gnss(fix, convert.EnuDatum(*DEFAULT_DATUM)), "sensor_msgs/msg/NavSatFix")


def test_missing_topics_and_garbage_are_reported(tmp_path, capsys):
    topics = Ros2Topics()
    only_imu = tmp_path / "only_imu"
    write_bag(only_imu, [(topics.imu, "sensor_msgs/msg/Imu", imu_bytes(T0 + 0.01 * i)) for i in range(5)])
    with pytest.raises(bags.BagError, match=r"only_imu: no gnss topic /gnss/fix \(sensor_msgs/msg/NavSatFix\); "
                                            r"no cmd_vel topic /cmd_vel"):
        bags.load_bag(only_imu, progress=False)

    # every topic there, but the fixes are garbage and one IMU message is cut short
    twist = serialize(convert.twist_from_cmd(CmdVel(v=0.5, omega=0.0), stamped=False), "geometry_msgs/msg/Twist")
    frame = RgbdFrame(header=Header(stamp=T0), rgb=np.zeros((24, 42, 3), np.uint8), depth=np.zeros((24, 42), np.uint16),
                      camera=CameraInfo(fx=30.0, fy=30.0, cx=21.0, cy=12.0, width=42, height=24),
                      T_base_camera=np.eye(4))
    color, depth, info = convert.ros_images_from_rgbd(frame)
    messages = [(topics.tf_static, "tf2_msgs/msg/TFMessage", serialize(convert.tf_static_from_rgbd(frame),
                                                                        "tf2_msgs/msg/TFMessage")),
                (topics.camera_info, "sensor_msgs/msg/CameraInfo", serialize(info, "sensor_msgs/msg/CameraInfo")),
                (topics.color, "sensor_msgs/msg/Image", serialize(color, "sensor_msgs/msg/Image")),
                (topics.depth, "sensor_msgs/msg/Image", serialize(depth, "sensor_msgs/msg/Image"))]
    for i in range(20):
        messages += [(topics.gnss, "sensor_msgs/msg/NavSatFix", b"\x00\x01\x00\x00garbage" if i else fix_bytes(T0)),
                     (topics.imu, "sensor_msgs/msg/Imu", imu_bytes(T0 + 0.01 * i)[: 20 if i == 3 else None]),
                     (topics.cmd_vel, "geometry_msgs/msg/Twist", twist)]
    garbage = tmp_path / "garbage"
    write_bag(garbage, messages)
    said: list[str] = []
    frames, states = bags.load_bag(garbage, progress=False, log=said.append, frame_size=FRAME_SIZE)
    assert len(frames) == 1 and states
    assert any("19 of 20 messages on /gnss/fix not used (malformed_cdr x19)" in s for s in said), said
    assert any("1 of 20 messages on /imu/data not used (malformed_cdr x1)" in s for s in said), said

    all_garbage = tmp_path / "all_garbage"
    write_bag(all_garbage, [m if m[0] != topics.gnss else (m[0], m[1], b"junk") for m in messages])
    with pytest.raises(bags.BagError, match=r"gnss: 20 of 20 messages on /gnss/fix not used \(unknown_encoding x20\)"):
        bags.load_bag(all_garbage, progress=False, log=said.append)

    elsewhere = serialize(convert.tf_static_from_rgbd(frame, camera_frame="elsewhere"), "tf2_msgs/msg/TFMessage")
    no_extrinsic = tmp_path / "no_extrinsic"
    write_bag(no_extrinsic, [(m[0], m[1], elsewhere) if m[0] == topics.tf_static else m for m in messages])
    with pytest.raises(bags.BagError, match=r"no RGB-D frame could be assembled \(.*"
                                            r"1 of 1 messages on /camera/aligned_depth_to_color/image_raw not used "
                                            r"\(no_transform x1\)"):
        bags.load_bag(no_extrinsic, progress=False, log=said.append)

    not_a_bag = tmp_path / "broken.bag"
    not_a_bag.write_bytes(b"#ROSBAG V2.0\nthis is no bag")
    (tmp_path / "broken_ros2").mkdir()
    (tmp_path / "broken_ros2" / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 9}\n")
    assert main(["dataset", "build", str(not_a_bag), str(only_imu), str(tmp_path / "broken_ros2"),
                 "-o", str(tmp_path / "data"), "--quiet"]) == 1
    said = capsys.readouterr().out
    assert "left out broken: broken.bag: not a readable bag" in said
    assert "left out only_imu: only_imu: no gnss topic" in said
    assert "left out broken_ros2: broken_ros2: not a readable bag" in said
    assert "Traceback" not in said


@pytest.mark.slow
def test_a_sim_drive_as_a_rosbag2_gives_its_recordings_dataset(tmp_path):
    """The same comparison on a real MuJoCo drive: collect's recording (sim sensors, the estimator's
    state as it ran) against its rosbag2 export, labelled with the estimator re-run over the bag."""
    from common.testing import free_port
    from deploy.launcher import profile_on_port
    from deploy.collect import collect
    from services.learner.settings import CollectSettings

    profile = profile_on_port("sim", free_port(), tmp_path / "sim.yaml", perception={"model": "geometric"})
    recordings = collect(CollectSettings(minutes=0.4, seeds=[1], driver="teleop", episode_s=24.0),
                         tmp_path / "runs", log_dir=str(tmp_path / "logs"), profile=str(profile))
    exported = []
    for recording in recordings:
        exported.append(tmp_path / f"{recording.stem}_ros2")
        assert main(["export", "rosbag2", str(recording), "-o", str(exported[-1]), "--quiet"]) == 0
    # Every recorded frame (collect records 4 a second): 2 fps would thin each side from its own first
    # pose, and the two would keep different frames.
    every_frame = SETTINGS.model_copy(update={"fps": 4.0})
    built = []
    for name, sources in (("recordings", recordings), ("bags", exported)):
        load = partial(bags.load_any, progress=False)
        built.append((dataset.build(sources, tmp_path / name, every_frame, progress=False, load=load), tmp_path / name))
    figures = compare(*built)
    print("sim recording vs its rosbag2:", figures)
    n_ours, n_bag, matched = figures["frames"]
    # The recorded state is the estimator service's, fed over Zenoh with its own timing; the bag's is
    # the same estimator stepped in stamp order, its ENU about the first fix. Measured (24 sim s, mixed
    # world 1): 99 and 98 frames, 98 matched, mean |mu difference| 0.003, mask IoU 0.92. Bounds: a tenth
    # of the frames, 0.03 in mu (the service's NMHE windows close at other instants than the replay's)
    # and IoU 0.85 (the two pose tracks differ by centimetres, which moves the swept footprint's edge).
    assert n_ours >= 10 and abs(n_bag - n_ours) <= 0.1 * n_ours and matched >= 0.9 * n_ours, figures
    assert figures["mean_abs_mu"] < 0.03 and figures["mask_iou"] > 0.85, figures
