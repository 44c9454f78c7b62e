"""Typed settings: a profile file (YAML in deploy/profiles), then the environment, then the command line.

A profile file holds the common settings at top level and one section per service:

    robot: wf1
    zenoh: {listen: ["tcp/127.0.0.1:7447"], connect: []}
    controller: {samples: 2048}

A service declares its tunables once, in a `ServiceSettings` subclass. `load_settings` (what a
service's `main` uses) reads the profile; environment variables `WAYFAST_<SERVICE>_<FIELD>` (nested
with `__`) override it, and `field=value` command-line overrides (dotted for nested fields, values
parsed as YAML) override both.

Settings built in code (`ControllerSettings(samples=4096)`) are exactly what was written plus the
defaults: neither the environment nor a profile is read. Code that wants the environment asks for it,
`ControllerSettings.from_environment("controller", samples=4096)` (values given > environment > defaults).
"""
from __future__ import annotations

import os
from contextvars import ContextVar
from pathlib import Path
from typing import Any, Literal, Optional, Self, TypeVar

import yaml
from pydantic import BaseModel, Field
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from common.cpu import CpuBudget

PROFILE_DIR = Path(__file__).resolve().parent.parent / "deploy" / "profiles"
ZENOH_DIR = PROFILE_DIR.parent / "zenoh"


class ZenohSettings(BaseModel):
    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    gossip_scouting: bool = True
    # A client waits this long for its router at open (a router started beside it may still be coming up).
    client_connect_timeout_s: float = Field(10.0, ge=0)
    config_file: Optional[str] = None  # a zenoh json5 config applied first (relative to deploy/zenoh)
    # TLS: paths to PEM files; used by tls/ and quic/ endpoints.
    tls_root_ca: Optional[str] = None
    tls_cert: Optional[str] = None
    tls_key: Optional[str] = None
    tls_verify_name: bool = False
    # user/password authentication of sessions (usrpwd): this side's credentials, and the
    # dictionary file a listening side checks them against.
    user: Optional[str] = None
    password: Optional[str] = None
    password_file: Optional[str] = None  # a user:password file; this side's password is read from it
    dictionary_file: Optional[str] = None
    # Zenoh's shared-memory transport (samples over 3 kB through a 16 MB pool per process on one host).
    # Off by default: with it, a receiver keeps a dead peer's pool mapped for good (eclipse-zenoh/zenoh#2787;
    # 16 MB more in every subscriber of the sim each time it restarted in `bench soak`), and one past its
    # RLIMIT_MEMLOCK drops shared-memory samples without a word (#2788). Over loopback TCP a 0.5 MB camera
    # frame costs 0.7 ms more CPU, sender and receiver together, and arrives 1.8 ms later (`wayfast bench
    # transport`, frame against frame_shm): 2 % of a core for the camera's 15 Hz to two subscribers.
    shared_memory: bool = False
    extra: dict[str, Any] = Field(default_factory=dict)  # raw zenoh config paths -> values


class ServiceSettings(BaseSettings):
    """Settings every service shares; services subclass it and add their own fields."""

    model_config = SettingsConfigDict(extra="forbid", env_nested_delimiter="__", validate_default=True,
                                      env_prefix="WAYFAST_")

    robot: str = "wf1"
    clock: Literal["wall", "sim"] = "wall"
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    diagnostics_period_s: float = Field(1.0, gt=0)
    log_level: str = "INFO"
    cpu: CpuBudget = Field(default_factory=CpuBudget)  # threads, cores, nice; unset fields: common.cpu.DEFAULTS

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings, file_secret_settings):
        loading = _LOADING.get()
        if loading is None:
            # Built in code: only what the caller passed (then the defaults); never the environment.
            if getattr(env_settings, "env_prefix", None) != settings_cls.model_config.get("env_prefix"):
                raise TypeError(f"{settings_cls.__name__}(_env_prefix=...) reads nothing from the environment: "
                                f"use {settings_cls.__name__}.from_environment(service, ...) or load_settings")
            return (init_settings,)
        _LOADING.set(None)  # for this construction only, not for any settings built while validating it
        # init (command line) > environment > profile file.
        return init_settings, env_settings, _ProfileSource(settings_cls, loading)

    @classmethod
    def from_environment(cls, service: str, /, **values: Any) -> Self:
        """`values` over the environment `WAYFAST_<SERVICE>_<FIELD>` (nested with `__`) over the defaults.
        No profile is read; `load_settings` adds one."""
        return _build(cls, service, {}, values)


# The profile data of the construction under way in this context (thread/task), set only by `_build`:
# None means the settings are being built in code and read nothing but their arguments.
_LOADING: ContextVar[Optional[dict[str, Any]]] = ContextVar("wayfast_settings_loading", default=None)


class _ProfileSource(PydanticBaseSettingsSource):
    def __init__(self, settings_cls, data: dict[str, Any]):
        super().__init__(settings_cls)
        self.data = data

    def get_field_value(self, field, field_name):  # pragma: no cover - __call__ is used instead
        return self.data.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(self.data)  # unknown keys reach validation, so a typo in a profile fails loudly


S = TypeVar("S", bound=ServiceSettings)


def resolve_profile(profile: str | os.PathLike | None) -> Optional[Path]:
    if profile is None:
        profile = os.environ.get("WAYFAST_PROFILE")
        if not profile:
            return None
    path = Path(profile)
    if not path.suffix:
        path = PROFILE_DIR / f"{profile}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"profile {profile!r} not found (looked for {path})")
    return path


def read_profile(profile: str | os.PathLike | None) -> dict[str, Any]:
    path = resolve_profile(profile)
    if path is None:
        return {}
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"profile {path} must be a mapping")
    return data


def parse_overrides(overrides: list[str] | None) -> dict[str, Any]:
    """["samples=4096", "zenoh.listen=[tcp/127.0.0.1:7447]"] -> nested dict."""
    out: dict[str, Any] = {}
    for item in overrides or []:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"override {item!r} is not field=value")
        node = out
        *parents, leaf = key.strip().split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = yaml.safe_load(raw)
    return out


def _deep_merge(base: dict, top: dict) -> dict:
    out = dict(base)
    for k, v in top.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def profile_section(data: dict[str, Any], service: str, overrides: list[str] | None = None) -> dict[str, Any]:
    """What a profile says to `service`: the common settings at top level under its own section, and
    `overrides` (field=value) on top."""
    section = data.get(service) or {}
    if not isinstance(section, dict):
        raise ValueError(f"profile section {service!r} must be a mapping")
    common_keys = {k: v for k, v in data.items() if k in ServiceSettings.model_fields}
    return _deep_merge(_deep_merge(common_keys, section), parse_overrides(overrides))


def _build(cls: type[S], service: str, profile: dict[str, Any], values: dict[str, Any]) -> S:
    """`cls` from `values` > environment `WAYFAST_<SERVICE>_<FIELD>` > `profile` (a section) > defaults."""
    token = _LOADING.set(profile)
    try:
        return cls(_env_prefix=f"{cls.model_config.get('env_prefix') or ''}{service.upper()}_", **values)
    finally:
        _LOADING.reset(token)


def load_settings(cls: type[S], service: str, profile=None, overrides: list[str] | None = None) -> S:
    """Build `cls` for `service`: `overrides` (field=value) > the environment > the profile > defaults."""
    return _build(cls, service, profile_section(read_profile(profile), service), parse_overrides(overrides))
