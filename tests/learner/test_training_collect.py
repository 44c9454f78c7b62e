"""Collection parts: exploration plans cross hard terrain, the recorder thins frames and never records
truth (real Zenoh on loopback), and a trained checkpoint is pushed to a real perception node."""
import argparse
import math
import re
import shutil
import time

import numpy as np
import pytest

from common import keys as K
from common.config import ServiceSettings
from common.messages import Header, Pose3, TruthPose
from common.node import Node
from common.testing import connect_zenoh, free_port, listen_zenoh
from services.learner import recording
from collections import Counter

from deploy.collect import (EXPLORE_SHARE, HARD_GROUND, SOFT_GROUND, SOLID, EpisodeRecorder, explore_shares,
                            header_stamp, plan_episode)
from deploy.learn import parse_shares

from training_synthetic import Scene, frame, state

terrain = pytest.importorskip("services.sim.terrain")


def classes_along(scenario, start, goal, step=0.1):
    n = int(math.hypot(goal[0] - start[0], goal[1] - start[1]) / step) + 1
    xs, ys = np.linspace(start[0], goal[0], n), np.linspace(start[1], goal[1], n)
    return {scenario.terrain_at(float(x), float(y)) for x, y in zip(xs, ys)}


def aims_at(scenario, plan, target) -> bool:
    """The straight drive meets the target, the border wall (which terrain_at does not know) included."""
    beyond_border = max(abs(plan.goal[0]), abs(plan.goal[1])) > scenario.size / 2 - 0.1
    return target in classes_along(scenario, plan.start[:2], plan.goal) or (target == "wall" and beyond_border)


def test_exploration_drives_across_what_it_aims_at():
    scenario = terrain.make_scenario("mixed", 1)
    rng = np.random.default_rng(0)
    kinds = set()
    for _ in range(20):
        plan = plan_episode(scenario, rng, explore=True)
        target = plan.kind.split(":")[1]
        kinds.add(target)
        assert plan.model == "blind"
        assert aims_at(scenario, plan, target)
        heading = math.atan2(plan.goal[1] - plan.start[1], plan.goal[0] - plan.start[0])
        assert abs(math.remainder(heading - plan.start[2], 2 * math.pi)) < 1e-6  # starts facing it
        assert scenario.terrain_at(*plan.start[:2]) not in SOLID
    assert kinds & set(HARD_GROUND) and kinds & set(SOLID)


def test_exploration_from_where_the_robot_is():
    scenario = terrain.make_scenario("mixed", 1)
    rng = np.random.default_rng(2)
    here = (0.0, 0.0)
    for _ in range(10):
        plan = plan_episode(scenario, rng, explore=True, origin=here)
        target = plan.kind.split(":")[1]
        assert plan.start[:2] == here
        assert target in classes_along(scenario, here, plan.goal)
        assert math.dist(here, plan.goal) <= 10.0 + 3.0 + 1e-6


def test_exploration_keeps_every_kind_in_its_share_border_wall_included():
    scenario = terrain.make_scenario("mixed", 1)  # no interior walls: only the border
    assert not [o for o in scenario.obstacles if o.kind == "wall"]
    rng = np.random.default_rng(3)
    explored = Counter()
    walls = []
    for _ in range(40):
        here = (float(rng.uniform(-15, 15)), float(rng.uniform(-15, 15)))
        plan = plan_episode(scenario, rng, explore=True, origin=here, explored=explored)
        if plan.kind == "explore:wall":
            walls.append(plan)
    assert sum(explored.values()) == 40
    absent = ("building", "deepsnow", "crustedmud")  # mixed worlds have none: the other kinds share their part
    assert not any(explored[k] for k in absent)
    present = {k: v for k, v in EXPLORE_SHARE.items() if k not in absent}
    for kind, share in present.items():
        assert abs(explored[kind] - share / sum(present.values()) * 40) <= 2, (kind, explored)
    face = scenario.size / 2 - 0.1
    for plan in walls:  # aimed through the border's inner face, the goal out of reach behind it
        assert max(abs(plan.goal[0]), abs(plan.goal[1])) > face
        assert math.dist(plan.start[:2], plan.goal) <= 10.0 + 2.0 + 1e-6


def test_an_explore_share_sets_its_kinds_part_and_the_others_split_the_rest():
    shares = explore_shares({"deepsnow": 0.7})
    assert shares["deepsnow"] == 0.7 and abs(sum(shares.values()) - 1.0) < 1e-9
    assert shares["tree"] / shares["snow"] == pytest.approx(EXPLORE_SHARE["tree"] / EXPLORE_SHARE["snow"])
    scenario = terrain.make_scenario("drifts", 1)
    rng = np.random.default_rng(5)
    explored = Counter()
    for _ in range(30):
        plan = plan_episode(scenario, rng, explore=True, explored=explored, shares=shares)
        assert aims_at(scenario, plan, plan.kind.split(":")[1]), plan
    # drifts worlds hold deep snow, snow, trees, rocks and the border wall: deep snow takes 0.7 of 30
    assert abs(explored["deepsnow"] - 21) <= 1, explored
    assert sum(explored.values()) == 30


def test_a_zero_share_leaves_its_kind_out_while_others_are_there():
    shares = explore_shares({"tree": 0.0, "rock": 0.0})
    scenario = terrain.make_scenario("mixed", 1)
    rng = np.random.default_rng(6)
    explored = Counter()
    for _ in range(20):
        plan_episode(scenario, rng, explore=True, explored=explored, shares=shares)
    assert not explored["tree"] and not explored["rock"] and sum(explored.values()) == 20, explored


@pytest.mark.parametrize("text, error", [("snowman=0.5", "unknown kind"), ("deepsnow=1.5", "in [0, 1]"),
                                         ("deepsnow=0.7,snow=0.5", "sum to at most 1"), ("deepsnow", "KIND=SHARE")])
def test_a_bad_explore_share_is_refused_with_what_is_wrong(text, error):
    with pytest.raises(argparse.ArgumentTypeError, match=re.escape(error)):
        parse_shares(text)
    assert parse_shares("deepsnow=0.6, crustedmud=0.1") == {"deepsnow": 0.6, "crustedmud": 0.1}


def test_urban_exploration_pushes_into_buildings_and_walls():
    scenario = terrain.make_scenario("urban", 1)
    rng = np.random.default_rng(4)
    explored = Counter()
    for _ in range(30):
        plan = plan_episode(scenario, rng, explore=True, explored=explored)
        target = plan.kind.split(":")[1]
        assert aims_at(scenario, plan, target), plan
    assert explored["building"] >= 2 and explored["wall"] >= 2, explored


def test_errands_stay_in_the_world_and_clear_of_obstacles():
    scenario = terrain.make_scenario("mixed", 2)
    rng = np.random.default_rng(1)
    for _ in range(20):
        plan = plan_episode(scenario, rng, explore=False, errand_model="geometric")
        assert plan.kind == "errand" and plan.model == "geometric"
        for x, y in (plan.start[:2], plan.goal):
            assert abs(x) < scenario.size / 2 and abs(y) < scenario.size / 2
            assert scenario.terrain_at(x, y) not in SOLID
        assert 6.0 <= math.dist(plan.start[:2], plan.goal) <= 15.0


def test_recorder_thins_frames_and_leaves_truth_out(tmp_path):
    port = free_port()
    pub_node = Node("sim", ServiceSettings(zenoh=listen_zenoh(port)))
    client = Node("collect", ServiceSettings(zenoh=connect_zenoh(port)))
    scene = Scene(width=48, height=32)
    path = tmp_path / "ep.mcap"
    try:
        time.sleep(0.5)
        rec = EpisodeRecorder(client.session, client.keys, path, rgbd_hz=4.0, metadata={"kind": "test"})
        time.sleep(0.5)
        import zenoh

        from common.codec import encode, encoding_for

        def put(rel, msg):
            pub_node.session.put(pub_node.keys(rel), encode(msg), encoding=zenoh.Encoding(encoding_for(type(msg))))

        for i in range(60):  # 2 s of sim time: frames at 15 Hz, states at 30 Hz, truth at 30 Hz
            t = i / 30.0
            put(K.STATE, state(t, 0.5 * t, 1.0))
            put(K.TRUTH_POSE, TruthPose(header=Header(stamp=t), pose=Pose3(x=0.5 * t)))
            if i % 2 == 0:
                put(K.RGBD, frame(scene, t, 0.5 * t))
            time.sleep(0.005)
        time.sleep(1.0)
        rec.close()
    finally:
        client.close()
        pub_node.close()
    topics = set()
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for _, channel, _ in make_reader(f).iter_messages():
            topics.add(channel.topic)
    assert not any("truth" in t for t in topics)
    frames, states = recording.load(path)
    assert len(states) == 60
    stamps = [f.stamp for _, f in frames]
    assert 7 <= len(stamps) <= 9 and np.all(np.diff(stamps) >= 0.25 - 1e-6)


def test_header_stamp_reads_only_the_header():
    from common.codec import encode

    assert header_stamp(encode(state(12.5, 0.0, 1.0))) == 12.5
    assert header_stamp(b"\x00garbage") is None


def test_push_swaps_a_running_perception_node(tmp_path):
    from common.traversability import checkpoint as ckpt
    from services.perception.node import build
    from services.perception.settings import PerceptionSettings
    from deploy.learn import push_bytes
    from common.traversability.travnet import TravNet

    port = free_port()
    server = Node("perception", PerceptionSettings(zenoh=listen_zenoh(port), model="geometric", device="cpu"))
    try:
        build(server)
        torch = pytest.importorskip("torch")
        torch.manual_seed(0)
        data = ckpt.to_bytes(TravNet(), {"frames": 1}, {"masked_mae": 0.1}, half=True)
        active = push_bytes(ServiceSettings(zenoh=connect_zenoh(port)), data, "learned-test", timeout=60.0)
        assert active == "learned-test"
    finally:
        server.close()


def test_learn_glues_build_train_eval_and_ship(tmp_path, monkeypatch):
    from common.traversability import checkpoint as ckpt
    from services.learner import evaluate as ev
    from deploy import learn as ln

    from training_synthetic import write_recording

    runs = tmp_path / "work" / "runs"
    runs.mkdir(parents=True)
    for i in range(2):
        write_recording(runs / f"r{i}.mcap", Scene(width=64, height=48), lambda x: 0.3 if 1.0 <= x < 1.8 else 1.0,
                        duration=5.0, frame_hz=4.0)
    monkeypatch.setitem(ln.PRESETS, "quick", ln.Preset(minutes=0.1, epochs=1, width=64, height=48, eval_frames=1,
                                                        eval_seeds=(101,)))
    shipped = tmp_path / "models" / "travnet_default.pt"
    monkeypatch.setattr(ev, "DEFAULT_CHECKPOINT", shipped)
    rc = ln.learn("quick", tmp_path / "work", start="dataset", push=False, ship=True)
    assert rc == 0
    _, card = ckpt.load(shipped)
    assert card["training_data"]["resolution"] == [64, 48]
    summary = (tmp_path / "work" / "learn.json").read_text()
    assert "mean_mu_by_terrain" in summary and "masked_mae" in summary
    # A resume past the dataset stage needs only the dataset, not the recordings it was built from.
    shutil.rmtree(runs)
    assert ln.learn("quick", tmp_path / "work", start="eval", push=False) == 0


@pytest.mark.parametrize("name, seed", [("mixed", 1), ("mixed", 2), ("urban", 1)])
def test_drives_into_obstacles_approach_over_firm_ground(name, seed):
    """Over relief, mud or snow on the way uphill holds a robot short of the obstacle it was sent to push."""
    scenario = terrain.make_scenario(name, seed)
    rng = np.random.default_rng(5)
    explored = Counter({k: 0 for k in HARD_GROUND})  # solid kinds furthest behind their share: drawn first
    solid = 0
    for _ in range(12):
        plan = plan_episode(scenario, rng, explore=True, explored=explored)
        target = plan.kind.split(":")[1]
        if target not in SOLID:
            continue
        solid += 1
        n = int(math.dist(plan.start[:2], plan.goal) / 0.1) + 1
        for x, y in zip(np.linspace(plan.start[0], plan.goal[0], n), np.linspace(plan.start[1], plan.goal[1], n)):
            here = scenario.terrain_at(float(x), float(y))
            if here in SOLID or max(abs(x), abs(y)) > scenario.size / 2 - 0.1:  # met it, or the border wall
                break
            assert here not in SOFT_GROUND, (plan, here)
    assert solid >= 4
