"""Latest-value inputs keep the newest message by stamp: a duplicate, or a message the network reordered
or held back, never replaces a newer one; a clock that stepped back (a sim reset, an NTP step) does not
freeze the input on a message from before the step."""
import time

import numpy as np

from common import keys as K
from common.clock import SimClock
from common.config import ServiceSettings
from common.messages import Pose3, State
from common.node import Latest, Node
from common.testing import connect_zenoh, free_port, listen_zenoh


def state(stamp: float, seq: int, x: float = 0.0) -> State:
    msg = State(pose=Pose3(x=x), covariance=np.eye(6))
    msg.header.stamp, msg.header.seq = stamp, seq
    return msg


def test_older_and_duplicate_messages_are_refused():
    clock = SimClock()
    clock.update(10.0)
    box: Latest[State] = Latest(clock)
    assert box._set(state(9.9, 5))
    assert box.take(0) is not None
    assert not box._set(state(9.9, 5))  # the same message again
    assert not box._set(state(9.8, 4))  # an older one, late
    assert box.get().header.seq == 5 and box.take(0) is None  # nothing new to take
    assert box._set(state(9.95, 6))
    assert box._set(state(10.3, 7))  # a publisher whose clock runs a little ahead of ours
    assert not box._set(state(10.2, 6))  # and its late message is still late


def test_a_clock_that_stepped_back_lets_the_new_timeline_in():
    clock = SimClock()
    clock.update(100.0)
    box: Latest[State] = Latest(clock)
    assert box._set(state(100.0, 7))
    clock.update(0.1)  # a new episode, or the robot's clock stepped back
    assert box._set(state(0.1, 1))
    assert box.get().header.stamp == 0.1
    clock.update(1e9)  # the same on a clock the sender does not share (stamps 2 s back: a new timeline)
    assert box._set(state(1e9, 2)) and box._set(state(1e9 - 2.0, 3))


def test_reordered_states_over_zenoh_are_counted_not_used():
    port = free_port()
    receiver = Node("receiver", ServiceSettings(zenoh=listen_zenoh(port)))
    sender = Node("sender", ServiceSettings(zenoh=connect_zenoh(port)))
    try:
        box = receiver.latest(K.STATE, State)
        pub = sender.publisher(K.STATE, State)
        now = time.time()
        deadline = time.monotonic() + 10
        while box.get() is None and time.monotonic() < deadline:  # until the route is up
            pub.put(State(pose=Pose3(x=0.0), covariance=np.eye(6)), stamp=now - 1.0)
            time.sleep(0.05)
        pub.put(State(pose=Pose3(x=2.0), covariance=np.eye(6)), stamp=now)
        pub.put(State(pose=Pose3(x=1.0), covariance=np.eye(6)), stamp=now - 0.04)  # arrives after a newer one
        deadline = time.monotonic() + 10
        while receiver.stats.counters.get(f"out_of_order/{K.STATE}", 0) < 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert receiver.stats.counters[f"out_of_order/{K.STATE}"] == 1
        assert box.get().pose.x == 2.0
    finally:
        sender.close()
        receiver.close()
