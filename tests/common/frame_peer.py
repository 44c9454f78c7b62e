"""A peer process that publishes camera-frame-sized samples until it is killed (test_zenoh)."""
import sys
import time

from common.config import ZenohSettings
from common.session import open_session
from common.testing import connect_zenoh

if __name__ == "__main__":
    session = open_session(ZenohSettings(**connect_zenoh(int(sys.argv[1]))))
    frame = bytes(700_000)
    while True:
        session.put("wayfast/test/frame", frame)
        time.sleep(0.02)
