"""Starting sidecar processes: ports outside the ephemeral range, and a sidecar that exits at start."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from filter.sidecar.client import SidecarUnavailable
from filter.sidecar.process import SidecarProcess, ephemeral_range, free_port
from tests.conftest import CARTPOLE


def test_free_ports_are_bindable_and_never_ephemeral():
    low, high = ephemeral_range()
    assert f"{low}\t{high}" == Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().strip()
    ports = {free_port() for _ in range(50)}
    assert all(not low <= p <= high and 1024 <= p <= 65535 for p in ports)
    with socket.socket() as s:
        s.bind(("127.0.0.1", ports.pop()))


def test_a_sidecar_that_exits_at_start_is_reported_at_once_with_its_exit_code():
    with pytest.raises(SidecarUnavailable, match=r"exited with code 2 before it answered"):
        SidecarProcess(CARTPOLE, "--deadline", "soon", wait=60.0)  # the CLI refuses the argument
