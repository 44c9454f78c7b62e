"""A second process for the exchange test: decodes whatever arrives under in/ by its
encoding's schema, re-encodes it and publishes it back under out/."""
import sys
import threading

import zenoh

from common.codec import DecodeError, decode_any, encode, encoding_for
from common.config import ZenohSettings
from common.session import open_session
from common.testing import connect_zenoh


def main(port: int) -> None:
    session = open_session(ZenohSettings(**connect_zenoh(port)))
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        if name == "quit":
            done.set()
            return
        try:
            msg = decode_any(sample.payload.to_bytes(), str(sample.encoding))
            session.put(f"wayfast/test/out/{name}", encode(msg), encoding=zenoh.Encoding(encoding_for(type(msg))),
                        congestion_control=zenoh.CongestionControl.BLOCK)
        except DecodeError as exc:
            session.put(f"wayfast/test/out/{name}", f"rejected: {exc}".encode(),
                        congestion_control=zenoh.CongestionControl.BLOCK)

    sub = session.declare_subscriber("wayfast/test/in/*", on_sample)
    session.put("wayfast/test/out/ready", b"ready", congestion_control=zenoh.CongestionControl.BLOCK)
    done.wait(60)
    sub.undeclare()
    session.close()


if __name__ == "__main__":
    main(int(sys.argv[1]))
