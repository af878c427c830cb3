"""The one place that builds Zenoh session configurations, and the run's key expressions.

Every process of a run opens its session through `open_session`. Multicast scouting is off
(two runs on one machine must never find each other by accident); endpoints are explicit.
The broker opens a router (or connects to an external one); participants open peers that
connect to it and listen on a loopback port of their own, so that data flows peer to peer
(the router only introduces them through gossip): measured 65-90 us per round trip against
about 450 us when every message passes through the router.

All keys of a run live under `cosim/<run_id>/`, so runs cannot cross-talk.
"""
from __future__ import annotations

import json
import re
import socket
from dataclasses import dataclass

import zenoh

from .schema import CaseError

_RUN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,63}$")


def check_run_id(run_id: str) -> str:
    if not _RUN_ID.match(run_id):
        raise CaseError(f"run id {run_id!r} must be 1-64 letters, digits, '_' or '-'")
    return run_id


def check_name(name: str, what: str = "participant name") -> str:
    if not _NAME.match(name):
        raise CaseError(f"{what} {name!r} must start with a letter and hold only letters, "
                         f"digits, '_' or '-' (at most 64)")
    return name


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run."""

    run_id: str

    def __post_init__(self):
        check_run_id(self.run_id)

    @property
    def root(self) -> str:
        return f"cosim/{self.run_id}"

    @property
    def to_broker(self) -> str:
        return f"{self.root}/ctl/broker"

    def control(self, participant: str) -> str:
        return f"{self.root}/ctl/to/{participant}"

    @property
    def broadcast(self) -> str:
        return f"{self.root}/ctl/all"

    def data(self, receiver: str) -> str:
        return f"{self.root}/data/{receiver}"

    def alive(self, name: str) -> str:
        return f"{self.root}/alive/{name}"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/alive/*"


def is_endpoint(ep: str) -> bool:
    return bool(re.match(r"^(tcp|udp|tls|quic)/[^:/\s]+:\d{1,5}$", ep)) or \
        bool(re.match(r"^unixsock-stream/\S+$", ep))


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free now (the OS picks it)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def session_config(mode: str, *, listen: list[str] | None = None,
                   connect: list[str] | None = None) -> zenoh.Config:
    """Config for a router, peer or client session with explicit endpoints and no multicast."""
    if mode not in ("router", "peer", "client"):
        raise ValueError(f"Zenoh mode must be router, peer or client, got {mode!r}")
    for ep in (listen or []) + (connect or []):
        if not is_endpoint(ep):
            raise CaseError(f"Zenoh endpoint {ep!r} must look like tcp/HOST:PORT")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen or []))
    conf.insert_json5("connect/endpoints", json.dumps(connect or []))
    if mode != "router" and connect:
        # Keep trying while the broker's router comes up instead of failing at once.
        conf.insert_json5("connect/timeout_ms", "10000")
        conf.insert_json5("connect/exit_on_failure", "true")
    return conf


def open_session(conf: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        raise ConnectionError(f"cannot open the Zenoh session: {e}") from None
