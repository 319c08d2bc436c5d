"""The one builder of Zenoh configurations in this project: loopback-only unless explicitly opted out.

Every session sets ``mode`` explicitly, disables multicast scouting and gossip, and listens/connects only on
``tcp/`` or ``tls/`` endpoints whose host is a loopback IP literal (``127.0.0.1``, ``[::1]``). The Zenoh
defaults (listen on ``tcp/[::]:0``, multicast scouting on) are never left in place: ``listen/endpoints`` is
always written, even when empty.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import zenoh

from .acl import access_control
from .config import EndpointError, ServiceConfig, TlsFiles, check_endpoints

__all__ = ["MODES", "check_config", "loopback_config", "open_session", "session_config"]

MODES = ("peer", "client", "router")


def loopback_config(
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    mode: str = "peer",
    *,
    tls: TlsFiles | None = None,
    access_control: Mapping[str, Any] | None = None,
    lease_ms: int = 1000,
    retry_ms: tuple[int, int] = (50, 500),
    low_latency: bool = False,
    allow_non_loopback: bool = False,
) -> zenoh.Config:
    """Build a Zenoh config with explicit mode, no multicast scouting, no gossip, and checked endpoints.

    ``tls`` turns on mutual TLS with one identity for both listening and connecting (endpoints must then be
    ``tls/``). ``access_control`` is the Zenoh ``access_control`` object (:mod:`filter.sidecar.acl`).
    ``lease_ms`` bounds how long a hung peer goes unnoticed (both sides should use the same value);
    ``retry_ms`` = (first, max) reconnect period in ms. ``low_latency`` selects Zenoh's low-latency unicast
    transport with QoS off (each put is written to the link by the calling thread, without the transmit
    thread's hop; no priorities); it helps only when both ends of a link set it, and a session that does
    not still connects to one that does. A peer opens even when nothing answers on its
    connect endpoints yet and connects when the other side appears; a client needs its router up.
    """
    if mode not in MODES:
        raise ValueError(f"Zenoh mode must be one of {MODES}, got {mode!r}")
    listen = check_endpoints(listen, allow_non_loopback=allow_non_loopback)
    connect = check_endpoints(connect, allow_non_loopback=allow_non_loopback)
    if tls is not None:
        tls.check()
        plain = [ep for ep in listen + connect if not ep.startswith("tls/")]
        if plain:
            raise EndpointError(f"TLS is configured but these endpoints are not tls/: {plain}")
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    retry = {"period_init_ms": retry_ms[0], "period_max_ms": retry_ms[1], "period_increase_factor": 2}
    config.insert_json5("connect/retry", json.dumps(retry))
    config.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    if tls is not None:
        ca, cert, key = (str(Path(p).resolve()) for p in (tls.ca, tls.cert, tls.key))
        tls_json = {
            "root_ca_certificate": ca,
            "listen_certificate": cert,
            "listen_private_key": key,
            "connect_certificate": cert,
            "connect_private_key": key,
            "enable_mtls": True,
            "verify_name_on_connect": True,
        }
        config.insert_json5("transport/link/tls", json.dumps(tls_json))
    if low_latency:
        config.insert_json5("transport/unicast/lowlatency", "true")
        config.insert_json5("transport/unicast/qos/enabled", "false")
    if access_control is not None:
        config.insert_json5("access_control", json.dumps(dict(access_control)))
    check_config(config, allow_non_loopback=allow_non_loopback)
    return config


def check_config(config: zenoh.Config, *, allow_non_loopback: bool = False) -> None:
    """Raise EndpointError unless mode is explicit, scouting and gossip are off, and endpoints pass."""
    mode = json.loads(config.get_json("mode"))
    if mode not in MODES:
        raise EndpointError(f"Zenoh config has no explicit mode (got {mode!r})")
    for key in ("scouting/multicast/enabled", "scouting/gossip/enabled"):
        if json.loads(config.get_json(key)) is not False:
            raise EndpointError(f"Zenoh config must set {key} = false")
    for key in ("listen/endpoints", "connect/endpoints"):
        endpoints = json.loads(config.get_json(key))
        if not isinstance(endpoints, list):
            raise EndpointError(
                f"Zenoh config must set {key} explicitly (the default listens on all interfaces)"
            )
        check_endpoints(endpoints, allow_non_loopback=allow_non_loopback)


def open_session(config: zenoh.Config, *, allow_non_loopback: bool = False) -> zenoh.Session:
    """Check the config and open a session; close it (``with``), or the process hangs at exit."""
    check_config(config, allow_non_loopback=allow_non_loopback)
    return zenoh.open(config)


def session_config(service: ServiceConfig) -> zenoh.Config:
    """The sidecar's Zenoh config: loopback endpoints, lease, and mTLS + ACL when ``tls`` is set."""
    tls = service.tls
    return loopback_config(
        []
        if service.mode == "client"
        else service.listen,  # a client reaches the fleet router, listens nowhere
        service.connect,
        service.mode,
        tls=tls,
        access_control=None if tls is None else access_control(service),
        lease_ms=int(service.lease * 1000),
        low_latency=service.low_latency,
        allow_non_loopback=service.allow_non_loopback,
    )
