"""Open a Zenoh session from ZenohSettings: peer mode, explicit endpoints, no multicast unless asked."""
from __future__ import annotations

import json
from pathlib import Path

import zenoh

from common.config import ZENOH_DIR, ZenohSettings


def zenoh_config(s: ZenohSettings) -> zenoh.Config:
    if s.config_file:
        path = Path(s.config_file)
        if not path.is_absolute() and not path.exists():
            path = ZENOH_DIR / path
        conf = zenoh.Config.from_file(str(path))
    else:
        conf = zenoh.Config()

    def put(path: str, value) -> None:
        conf.insert_json5(path, json.dumps(value))

    put("mode", s.mode)
    if s.listen:
        put("listen/endpoints", s.listen)
    if s.connect:
        put("connect/endpoints", s.connect)
    if s.mode == "client":
        put("connect/timeout_ms", int(s.client_connect_timeout_s * 1000))
    put("scouting/multicast/enabled", s.multicast_scouting)
    put("scouting/gossip/enabled", s.gossip_scouting)
    put("transport/shared_memory/enabled", s.shared_memory)
    if s.tls_root_ca:
        put("transport/link/tls/root_ca_certificate", str(s.tls_root_ca))
    if s.tls_cert and s.tls_key:
        put("transport/link/tls/listen_certificate", str(s.tls_cert))
        put("transport/link/tls/listen_private_key", str(s.tls_key))
        put("transport/link/tls/connect_certificate", str(s.tls_cert))
        put("transport/link/tls/connect_private_key", str(s.tls_key))
    if s.tls_root_ca or s.tls_cert:
        put("transport/link/tls/verify_name_on_connect", s.tls_verify_name)
    if s.user is not None:
        put("transport/auth/usrpwd/user", s.user)
        put("transport/auth/usrpwd/password", s.password if s.password is not None else _password_from_file(s))
    if s.dictionary_file:
        put("transport/auth/usrpwd/dictionary_file", str(s.dictionary_file))
    for path, value in s.extra.items():
        put(path, value)
    return conf


def _password_from_file(s: ZenohSettings) -> str:
    if not s.password_file:
        raise ValueError(f"zenoh user {s.user!r} needs a password or a password_file")
    for line in Path(s.password_file).read_text().splitlines():
        user, sep, password = line.strip().partition(":")
        if sep and user == s.user:
            return password
    raise ValueError(f"no password for {s.user!r} in {s.password_file}")


def open_session(s: ZenohSettings) -> zenoh.Session:
    return zenoh.open(zenoh_config(s))
