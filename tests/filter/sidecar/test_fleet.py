"""Several robots' sidecars side by side, keyed by name: peer-to-peer, and through a loopback fleet router."""

import socket
import time

import pytest

from filter import load_config
from filter.sidecar.client import SafetyFilterClient
from filter.sidecar.config import service_config, with_service
from filter.sidecar.process import stop_process
from tests.conftest import CARTPOLE

CONFIG = str(CARTPOLE)
X, U = [0.0, 0.0, 0.05, 0.0], [1.0]
ROBOTS = ("alpha", "beta")


def as_robot(name, mode="peer"):
    cfg = load_config(CONFIG)
    return with_service(cfg, service_config(cfg).model_copy(update={"robot": name, "mode": mode}))


def wait_for_port(endpoint, seconds=30.0):
    host, port = endpoint.split("/")[1].rsplit(":", 1)
    end = time.monotonic() + seconds
    while True:
        try:
            socket.create_connection((host, int(port)), timeout=1).close()
            return
        except OSError:
            if time.monotonic() > end:
                raise
            time.sleep(0.1)


def check_each_answers_for_itself(clients):
    for name, client in clients.items():
        client.wait(30)
        assert client.filter(X, U).command.tolist() == U
        assert client.status()["robot"] == name


def test_two_sidecars_side_by_side(free_port, spawn):
    endpoints = {name: f"tcp/127.0.0.1:{free_port()}" for name in ROBOTS}
    procs = [
        spawn(CONFIG, "--robot", name, "--listen", ep, "--log-level", "WARNING")
        for name, ep in endpoints.items()
    ]
    clients = {}
    try:
        clients = {
            name: SafetyFilterClient(as_robot(name), ep, timeout=5.0) for name, ep in endpoints.items()
        }
        check_each_answers_for_itself(clients)
    finally:
        for c in clients.values():
            c.close()
        assert [stop_process(p) for p in procs] == [0] * len(procs)


@pytest.mark.slow
def test_fleet_through_a_router(free_port, spawn):
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = spawn("--router", router_ep)
    procs, clients = [], {}
    try:
        wait_for_port(router_ep)  # client-mode sessions need their router up
        for name in ROBOTS:
            args = [
                "--robot",
                name,
                "--zenoh-mode",
                "client",
                "--connect",
                router_ep,
                "--log-level",
                "WARNING",
            ]
            procs.append(spawn(CONFIG, *args))
        clients = {
            name: SafetyFilterClient(as_robot(name, "client"), router_ep, timeout=5.0) for name in ROBOTS
        }
        check_each_answers_for_itself(clients)
    finally:
        for c in clients.values():
            c.close()
        assert [stop_process(p) for p in procs] == [0] * len(procs)
        assert stop_process(router) == 0
