"""`wayfast bench fuzz-coverage`: atheris (libFuzzer) on our decoders and the ROS 2 bridge's, seeded from
a recording and the rosbag2 `wayfast export rosbag2` makes of it (rosbag2's mcap storage, CDR per the ROS 2
type definitions of common/ros2/types.py's typestore)."""
import json

import numpy as np

from common.messages import CameraInfo, Clock, CmdVel, GnssFix, Imu, RgbdFrame, TraversabilityMap
from deploy.cli import main
from deploy.fuzz_coverage import seeds_from, summarize
from services.learner.recording import RecordingWriter

T0 = 1_700_000_000.0


def write_recording(path) -> None:
    camera = CameraInfo(fx=20.0, fy=20.0, cx=8.0, cy=6.0, width=16, height=12)
    rng = np.random.default_rng(0)
    with RecordingWriter(path) as rec:
        for i in range(5):
            t = T0 + 0.1 * i

            def put(key, msg):
                msg.header.stamp = t
                rec.add(key, msg, int(t * 1e9))

            put("clock", Clock(time=t))
            put("sensors/gnss", GnssFix(position=np.array([0.1 * i, 0.0, 0.0]), covariance=np.eye(3) * 0.01))
            put("sensors/imu", Imu(angular_velocity=np.zeros(3), linear_acceleration=np.array([0.0, 0.0, 9.81]),
                                   roll=0.0, pitch=0.0, compass_yaw=0.2))
            put("cmd_vel", CmdVel(v=0.5, omega=0.1))
            put("sensors/rgbd", RgbdFrame(rgb=rng.integers(0, 255, (12, 16, 3), dtype=np.uint8),
                                          depth=np.full((12, 16), 1500, np.uint16), camera=camera,
                                          T_base_camera=np.eye(4)))
            put("traversability", TraversabilityMap(kind="bev", mu=np.ones((4, 5), np.float32), source_stamp=t))


def test_the_decoders_are_fuzzed_from_a_recording_and_its_rosbag2_and_nothing_escapes(tmp_path):
    recording, bag, report = tmp_path / "drive.mcap", tmp_path / "bag", tmp_path / "fuzz.json"
    write_recording(recording)
    assert main(["export", "rosbag2", str(recording), "-o", str(bag), "--quiet"]) == 0
    seeds = seeds_from([str(recording), str(bag)])
    assert {s.decoder for s in seeds} == {"wayfast", "ros2"}
    assert {"sensor_msgs/msg/NavSatFix", "sensor_msgs/msg/Imu", "sensor_msgs/msg/Image"} <= {s.name for s in seeds}

    rc = main(["bench", "fuzz-coverage", "--seeds", str(recording), str(bag), "--runs", "4000",
               "--artifacts", str(tmp_path / "findings"), "--json", str(report)])
    r = json.loads(report.read_text())
    assert rc == 0 and r["rc"] == 0 and r["findings"] == [], r
    assert r["runs"] == 4000
    assert r["coverage"] > r["coverage_seeds"] > 0  # instrumented: it reached code the seeds alone did not


def test_a_torn_seed_file_is_refused_with_its_name(tmp_path, capsys):
    torn = tmp_path / "torn.mcap"
    write_recording(torn)
    torn.write_bytes(torn.read_bytes()[:200])
    assert main(["bench", "fuzz-coverage", "--seeds", str(torn), "--runs", "10"]) == 2
    assert "torn.mcap" in capsys.readouterr().err


def test_a_finding_is_reported_with_its_input():
    output = "\n".join([
        "#2\tINITED cov: 146 ft: 226 corp: 15/1407Kb exec/s: 0 rss: 313Mb",
        "#4096\tpulse  cov: 162 ft: 246 corp: 29/1446Kb lim: 509185 exec/s: 1365 rss: 313Mb",
        " === Uncaught Python exception: ===",
        "Traceback (most recent call last):",
        '  File "common/codec.py", line 130, in decode',
        "KeyError: 'frame'",
        "==12== ERROR: libFuzzer: deadly signal",
        "artifact_prefix='out/'; Test unit written to out/crash-da39a3ee5e6b4b0d3255bfef95601890afd80709",
    ])
    r = summarize(output, rc=1)
    assert r["findings"] == ["out/crash-da39a3ee5e6b4b0d3255bfef95601890afd80709"]
    assert r["exception"] == "KeyError: 'frame'" and r["coverage_seeds"] == 146 and r["coverage"] == 162 and r["runs"] == 4096
