"""The ``service:`` block of a plant config: robot key, Zenoh session, endpoints, deadline, secure profile.

In-process users never need it: :class:`filter.FilterConfig` keeps the block as plain data, and the sidecar,
its clients and the robot link validate it here (:func:`service_config`). Endpoints must be ``tcp/`` or
``tls/`` on a loopback IP literal (``127.0.0.1``, ``[::1]``) unless ``allow_non_loopback`` is set.
"""

from __future__ import annotations

import argparse
import ipaddress
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from filter.config import ConfigError, FilterConfig, load_config

__all__ = [
    "EndpointError",
    "ServiceConfig",
    "TlsFiles",
    "check_endpoints",
    "configure",
    "identity",
    "is_loopback_endpoint",
    "load_service_profile",
    "parse_endpoint",
    "service_config",
    "with_service",
]

_ENDPOINT = re.compile(r"^(?P<proto>[a-z0-9-]+)/(?P<host>\[[0-9A-Fa-f:.]+\]|[^:/\[\]]+):(?P<port>\d{1,5})$")
_LOOPBACK_PROTOCOLS = ("tcp", "tls")
CA_NAME = "ca"  # the CA's files in a certificate directory: ca.pem, ca.key


class EndpointError(ValueError):
    """An endpoint that is malformed, or not loopback while non-loopback endpoints are not allowed."""


class TlsFiles(BaseModel):
    """PEM files of one mTLS identity: the CA that signs every identity, and this identity's cert and key."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    ca: Path
    cert: Path
    key: Path

    def relative_to(self, base: Path) -> TlsFiles:
        """The same files with relative paths taken from ``base`` (e.g. the YAML file's directory)."""
        return TlsFiles(**{name: Path(base) / getattr(self, name) for name in ("ca", "cert", "key")})

    def check(self) -> None:
        """Raise FileNotFoundError naming the first missing file."""
        for name in ("ca", "cert", "key"):
            path = Path(getattr(self, name))
            if not path.is_file():
                raise FileNotFoundError(
                    f"TLS {name} file not found: {path} (generate with: python -m filter.sidecar.tls)"
                )


def identity(cert_dir: str | Path, common_name: str) -> TlsFiles:
    """The files ``issue`` wrote for ``common_name`` in ``cert_dir`` (not checked for existence)."""
    cert_dir = Path(cert_dir)
    return TlsFiles(
        ca=cert_dir / f"{CA_NAME}.pem",
        cert=cert_dir / f"{common_name}.pem",
        key=cert_dir / f"{common_name}.key",
    )


def parse_endpoint(endpoint: str) -> tuple[str, str, int]:
    """Split ``proto/host:port`` into (proto, unbracketed host, port); EndpointError if malformed."""
    match = _ENDPOINT.match(endpoint)
    if match is None:
        raise EndpointError(
            f"malformed Zenoh endpoint {endpoint!r}: expected proto/host:port, e.g. tcp/127.0.0.1:7447"
        )
    port = int(match["port"])
    if port > 65535:
        raise EndpointError(f"port out of range in endpoint {endpoint!r}")
    return match["proto"], match["host"].strip("[]"), port


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for ``tcp/`` or ``tls/`` endpoints on a loopback IP literal; host names do not count."""
    try:
        proto, host, _ = parse_endpoint(endpoint)
        return proto in _LOOPBACK_PROTOCOLS and ipaddress.ip_address(host).is_loopback
    except (EndpointError, ValueError):
        return False


def check_endpoints(endpoints: Iterable[str], *, allow_non_loopback: bool = False) -> list[str]:
    """Return the endpoints as a list; raise EndpointError for a malformed one or a non-loopback one."""
    checked = []
    for endpoint in endpoints:
        parse_endpoint(endpoint)
        if not allow_non_loopback and not is_loopback_endpoint(endpoint):
            raise EndpointError(
                f"endpoint {endpoint!r} is not loopback (tcp/ or tls/ on 127.0.0.1 or [::1]); "
                "set allow_non_loopback to use it"
            )
        checked.append(endpoint)
    return checked


class ServiceConfig(BaseModel):
    """The Zenoh sidecar: robot key, session mode and loopback endpoints, command deadline, telemetry rate,
    receive loop, and the secure profile (mTLS identity + the certificate common names allowed per role).

    Endpoints must be ``tcp/`` or ``tls/`` on ``127.0.0.1`` / ``[::1]`` unless ``allow_non_loopback`` is set.
    Relative TLS paths are taken from the YAML file's directory.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    robot: str = Field(pattern=r"^[A-Za-z0-9_\-]+$")
    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] = Field(default_factory=list)
    deadline: float = Field(default=0.02, gt=0, description="max command age, s")
    status_rate: float = Field(default=5.0, gt=0, le=100, description="telemetry on …/status, Hz")
    receive: Literal["callback", "poll"] = Field(
        default="callback", description="poll: busy-polling receive loop (lower latency, burns one core)"
    )
    low_latency: bool = Field(
        default=True,
        description="Zenoh's low-latency unicast transport (QoS off; no extra CPU: each put is written by "
        "the calling thread); set it alike on every session",
    )
    lease: float = Field(
        default=1.0, ge=0.1, le=60, description="Zenoh lease: a hung peer is dropped after it, s"
    )
    require_policy_token: bool = Field(
        default=True, description="relay: without the policy's liveliness token every command is refused"
    )
    max_requesters: int = Field(
        default=16, ge=1, le=1024, description="request/reply: filter memories kept, one per requester id"
    )
    tls: TlsFiles | None = Field(default=None, description="the sidecar's mTLS identity; enables the ACL")
    policy_identities: list[str] = Field(default_factory=list, description="cert CNs that may command")
    robot_identities: list[str] = Field(default_factory=list, description="cert CNs that may send state")
    monitor_identities: list[str] = Field(default_factory=list, description="cert CNs that may read status")
    allow_non_loopback: bool = Field(default=False, description="explicit opt-in for non-loopback endpoints")

    @model_validator(mode="after")
    def _endpoints(self) -> ServiceConfig:
        if not self.listen and not self.connect:
            raise ValueError("listen and connect are both empty: the sidecar would be unreachable")
        for name in ("listen", "connect"):
            check_endpoints(getattr(self, name), allow_non_loopback=self.allow_non_loopback)
        if self.tls is not None:
            plain = [ep for ep in self.listen + self.connect if not ep.startswith("tls/")]
            if plain:
                raise ValueError(f"tls is set but these endpoints are not tls/: {plain}")
            if not self.policy_identities:
                raise ValueError("tls is set (access control on) but policy_identities is empty")
        elif self.policy_identities or self.robot_identities or self.monitor_identities:
            raise ValueError("*_identities are certificate common names: they need tls")
        return self


def service_config(cfg: FilterConfig) -> ServiceConfig:
    """The validated ``service:`` block of ``cfg`` (:class:`ConfigError` naming the field if it is bad or
    missing); relative TLS paths start at the YAML file's directory."""
    source = cfg.source or "configuration"
    if cfg.service is None:
        raise ConfigError(f"{source}: no service: block (the sidecar needs at least service.robot)")
    service = _validated(cfg.service, source)
    if service.tls is not None and cfg.source:
        service = service.model_copy(
            update={"tls": service.tls.relative_to(Path(cfg.source).resolve().parent)}
        )
    return service


def with_service(cfg: FilterConfig, service: ServiceConfig) -> FilterConfig:
    """``cfg`` with its ``service:`` block replaced by ``service``."""
    return cfg.model_copy(update={"service": service.model_dump(mode="json")})


_OVERRIDES = {  # command-line dest -> ServiceConfig field
    "robot": "robot",
    "zenoh_mode": "mode",
    "listen": "listen",
    "connect": "connect",
    "receive": "receive",
    "low_latency": "low_latency",
    "deadline": "deadline",
}


def configure(args: argparse.Namespace) -> tuple[FilterConfig, ServiceConfig]:
    """The config named by ``args`` and its service block with the command-line overrides applied
    (validated again)."""
    cfg = load_config(args.config)
    if getattr(args, "service", None) is not None:
        service = load_service_profile(args.service).model_dump()
    else:
        service = service_config(cfg).model_dump()
    for dest, field in _OVERRIDES.items():
        value = getattr(args, dest, None)
        if value is not None:
            service[field] = value
    return cfg, _validated(service, "command-line service settings")


def load_service_profile(path: Path) -> ServiceConfig:
    """A ``service:`` block from its own YAML file; relative TLS paths start at that file's directory."""
    try:
        raw = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"cannot read service profile {path}: {e}") from e
    service = _validated(raw.get("service", raw) if isinstance(raw, dict) else raw, str(path))
    if service.tls is not None:
        service = service.model_copy(update={"tls": service.tls.relative_to(Path(path).resolve().parent)})
    return service


def _validated(block, source: str) -> ServiceConfig:
    try:
        return ServiceConfig.model_validate(block)
    except ValidationError as e:
        problems = "; ".join(
            f"{'.'.join(map(str, err['loc'])) or 'service'}: {err['msg']}" for err in e.errors()
        )
        raise ConfigError(f"{source}: invalid service: {problems}") from None
