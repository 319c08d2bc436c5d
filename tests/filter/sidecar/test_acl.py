"""The secure profile: mTLS on loopback; access control by certificate CN in the sidecar and the driver."""

import time

import pytest
import yaml

from filter import Mode, Reason
from filter.sidecar.client import RobotLink, SafetyFilterClient, SidecarUnavailable
from filter.sidecar.config import identity, load_service_profile
from filter.sidecar.keys import Keys
from filter.sidecar.process import SidecarProcess, free_port
from filter.sidecar.session import loopback_config, open_session
from filter.sidecar.tls import issue
from filter.sidecar.wire import encode_request
from tests.conftest import CARTPOLE, CONFIGS

CONFIG = str(CARTPOLE)
PROFILE = CONFIGS / "secure" / "cartpole-service.yaml"
X, U = [0.0, 0.0, 0.05, 0.0], [1.0]


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    root = tmp_path_factory.mktemp("pki")
    for name in ("sidecar", "policy", "robot", "intruder"):
        issue(root / "certs", name, days=1)
    issue(root / "other-ca", "policy", days=1)  # right name, wrong CA
    return root


@pytest.fixture(scope="module")
def secure(certs):
    """The shipped profile on a free port, with this module's certificates."""
    raw = yaml.safe_load(PROFILE.read_text())
    profile = certs / "service.yaml"
    profile.write_text(yaml.safe_dump(raw))  # the shipped profile, relative paths now under ``certs``
    endpoint = f"tls/127.0.0.1:{free_port()}"
    root = certs / "certs"
    assert load_service_profile(profile).tls.ca == root / "ca.pem"
    served = SidecarProcess(
        CONFIG,
        "--service",
        str(profile),
        "--log-level",
        "WARNING",
        endpoint=endpoint,
        tls=identity(root, "policy"),
    )
    yield endpoint, root
    assert served.close() == 0


def test_the_right_identity_is_served(secure):
    endpoint, pki = secure
    with SafetyFilterClient(CONFIG, endpoint, tls=identity(pki, "policy"), timeout=2.0) as c:
        c.wait(10)
        assert c.filter(X, U).mode is Mode.PASS
        assert c.design()["plant"] == "cartpole"


def test_a_client_without_certificate_cannot_connect(secure):
    endpoint, _ = secure
    with pytest.raises(ValueError, match="TLS endpoint"):
        SafetyFilterClient(CONFIG, endpoint)
    with open_session(loopback_config((), [endpoint], "peer")) as s:  # bypass the client's own check
        replies = list(s.get(Keys("cartpole").filter, payload=encode_request(1, 0, X, U), timeout=1.0))
        assert replies == [] and list(s.info.peers_zid()) == []


def test_a_certificate_from_another_ca_cannot_connect(secure, certs):
    endpoint, _ = secure
    with SafetyFilterClient(CONFIG, endpoint, tls=identity(certs / "other-ca", "policy"), timeout=1.0) as c:
        with pytest.raises(SidecarUnavailable):
            c.wait(2)
        assert list(c.session.info.peers_zid()) == []


@pytest.mark.parametrize("name", ["intruder", "robot"])
def test_an_authenticated_client_with_the_wrong_identity_is_denied(secure, name):
    endpoint, pki = secure
    with SafetyFilterClient(CONFIG, endpoint, tls=identity(pki, name), timeout=1.0) as c:
        time.sleep(0.5)
        assert list(c.session.info.peers_zid()) != []  # TLS succeeded: the ACL is what refuses
        with pytest.raises(SidecarUnavailable, match="is this identity allowed"):
            c.filter(X, U)


def step(robot):
    reply = robot.recv(robot.send_state(X))
    return None if reply is None else reply.decision


def test_only_the_policy_identity_commands_the_relay(secure):
    endpoint, pki = secure
    with (
        SafetyFilterClient(CONFIG, endpoint, tls=identity(pki, "policy"), timeout=2.0) as policy,
        SafetyFilterClient(CONFIG, endpoint, tls=identity(pki, "intruder"), timeout=2.0) as intruder,
        RobotLink(
            CONFIG, endpoint, tls=identity(pki, "robot"), timeout=2.0, sidecar_identities=["sidecar"]
        ) as robot,
    ):
        robot.wait(10)
        end = time.monotonic() + 15
        while True:  # the policy's token and commands get through
            policy.send_command(U)
            d = step(robot)
            if (d is not None and d.mode is Mode.PASS) or time.monotonic() > end:
                break
        assert d.mode is Mode.PASS
        for _ in range(20):  # the intruder's commands are never used: the policy's go stale
            intruder.send_command(U)
            time.sleep(0.005)
        d = step(robot)
        assert (d.mode, d.reason) == (Mode.FALLBACK, Reason.STALE_COMMAND)
        received = []
        sub = robot.session.declare_subscriber(robot.keys.cmd_safe, lambda s: received.append(s))
        try:  # nobody but the sidecar puts on cmd/safe
            for _ in range(10):
                policy.session.put(policy.keys.cmd_safe, b"forged")
            time.sleep(0.3)
            assert b"forged" not in [s.payload.to_bytes() for s in received]
        finally:
            sub.undeclare()


def test_the_robot_driver_accepts_safe_commands_only_from_the_sidecar_identity(secure):
    endpoint, pki = secure
    with (
        SafetyFilterClient(CONFIG, endpoint, tls=identity(pki, "policy"), timeout=2.0) as policy,
        RobotLink(
            CONFIG, endpoint, tls=identity(pki, "robot"), timeout=0.5, sidecar_identities=["not-it"]
        ) as robot,
    ):
        time.sleep(0.5)
        for _ in range(5):
            policy.send_command(U)
            assert step(robot) is None
