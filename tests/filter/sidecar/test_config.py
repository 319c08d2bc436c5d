"""Service configuration: loopback-only endpoints unless explicitly opted out, secure-profile consistency."""

import json

import pytest
from pydantic import ValidationError

from filter.sidecar.acl import access_control
from filter.sidecar.config import EndpointError, ServiceConfig, is_loopback_endpoint, load_service_profile
from filter.sidecar.session import check_config, loopback_config
from tests.conftest import CONFIGS

TLS = {"ca": "ca.pem", "cert": "s.pem", "key": "s.key"}


@pytest.mark.parametrize(
    "endpoint, loopback",
    [
        ("tcp/127.0.0.1:7447", True),
        ("tls/127.0.0.1:7447", True),
        ("tcp/[::1]:7447", True),
        ("tcp/127.0.0.2:7447", True),
        ("tcp/0.0.0.0:7447", False),
        ("tcp/[::]:7447", False),
        ("tcp/10.1.2.3:7447", False),
        ("tcp/localhost:7447", False),  # names may resolve elsewhere
        ("udp/127.0.0.1:7447", False),
        ("tcp/127.0.0.1", False),
        ("tcp/127.0.0.1:99999", False),
    ],
)
def test_loopback_endpoints(endpoint, loopback):
    assert is_loopback_endpoint(endpoint) is loopback


@pytest.mark.parametrize("listen", [["tcp/0.0.0.0:7447"], ["tcp/[::]:0"], ["tcp/192.168.1.5:7447"], []])
def test_service_refuses_non_loopback_or_no_endpoint(listen):
    with pytest.raises(ValidationError):
        ServiceConfig(robot="r", listen=listen)


def test_non_loopback_needs_the_explicit_opt_in():
    with pytest.raises(ValidationError, match="allow_non_loopback"):
        ServiceConfig(robot="r", listen=["tcp/10.0.0.2:7447"])
    assert ServiceConfig(robot="r", listen=["tcp/10.0.0.2:7447"], allow_non_loopback=True).listen
    with pytest.raises(EndpointError):
        loopback_config(["tcp/10.0.0.2:7447"])


def test_tls_profile_consistency():
    with pytest.raises(ValidationError, match="not tls/"):
        ServiceConfig(robot="r", listen=["tcp/127.0.0.1:1"], tls=TLS, policy_identities=["p"])
    with pytest.raises(ValidationError, match="policy_identities is empty"):
        ServiceConfig(robot="r", listen=["tls/127.0.0.1:1"], tls=TLS)
    with pytest.raises(ValidationError, match="need tls"):
        ServiceConfig(robot="r", policy_identities=["p"])


def test_every_zenoh_config_is_explicit_and_scouting_free():
    c = loopback_config(["tcp/127.0.0.1:7447"], ["tcp/127.0.0.1:7448"], "client")
    check_config(c)
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("scouting/gossip/enabled")) is False
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    empty = loopback_config()
    assert json.loads(empty.get_json("listen/endpoints")) == []  # never the default tcp/[::]:0
    assert json.loads(empty.get_json("transport/unicast/lowlatency")) is False


def test_low_latency_selects_zenohs_lowlatency_transport_without_qos():
    c = loopback_config(["tcp/127.0.0.1:7447"], low_latency=True)
    assert json.loads(c.get_json("transport/unicast/lowlatency")) is True
    assert json.loads(c.get_json("transport/unicast/qos/enabled")) is False
    assert ServiceConfig(robot="r").low_latency is True  # the default: no extra CPU, a thread hop less
    with pytest.raises(ValidationError, match="low_latency"):
        ServiceConfig(robot="r", low_latency="fast")


def test_shipped_secure_profile_and_its_acl():
    service = load_service_profile(CONFIGS / "secure" / "cartpole-service.yaml")
    assert service.tls.ca.is_absolute() and service.tls.ca.name == "ca.pem"
    assert all(ep.startswith("tls/127.0.0.1:") for ep in service.listen)
    acl = access_control(service)
    assert acl["enabled"] and acl["default_permission"] == "deny"
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects == {"policy": ["policy"], "robot": ["robot"], "monitor": ["monitor"]}
    put_rules = {(r["flows"][0], k) for r in acl["rules"] if "put" in r["messages"] for k in r["key_exprs"]}
    assert ("ingress", "safety/cartpole/cmd/safe") not in put_rules  # nobody may put the safe command
    policy_rules = next(p["rules"] for p in acl["policies"] if p["subjects"] == ["policy"])
    policy_puts = {
        k
        for r in acl["rules"]
        if r["id"] in policy_rules and r["flows"] == ["ingress"] and "put" in r["messages"]
        for k in r["key_exprs"]
    }
    assert policy_puts == {"safety/cartpole/cmd/raw"}
