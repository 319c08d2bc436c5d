"""The client without a sidecar: a clear, prompt error rather than a hang or a made-up command."""

import pytest

from filter.sidecar.client import RobotLink, SafetyFilterClient, SidecarUnavailable
from tests.conftest import CARTPOLE

CONFIG = str(CARTPOLE)


@pytest.fixture
def nobody(free_port):
    return f"tcp/127.0.0.1:{free_port()}"  # nothing listens here


def test_no_sidecar_is_a_clear_error(nobody):
    with SafetyFilterClient(CONFIG, nobody, timeout=0.2) as client:
        with pytest.raises(SidecarUnavailable, match=rf"no sidecar for robot 'cartpole' .* via {nobody}"):
            client.filter([0.0] * 4, [0.0])
        with pytest.raises(SidecarUnavailable):
            client.status()
        with pytest.raises(SidecarUnavailable, match="within 0.3 s"):
            client.wait(0.3)


def test_robot_link_without_sidecar_receives_nothing(nobody):
    with RobotLink(CONFIG, nobody, timeout=0.1) as robot:
        assert not robot.matching
        assert robot.recv(robot.send_state([0.0] * 4)) is None


def test_robot_name_without_sidecar_cannot_learn_sizes(nobody):
    with SafetyFilterClient("cartpole", nobody, timeout=0.2) as client:
        with pytest.raises(SidecarUnavailable):
            client.filter([0.0] * 4, [0.0])


def test_a_driver_acl_needs_tls(nobody):
    with pytest.raises(ValueError, match="need tls"):
        RobotLink(CONFIG, nobody, sidecar_identities=["sidecar"])
