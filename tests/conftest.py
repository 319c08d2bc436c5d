"""Shared test set-up: where the repository and its configs are, and processes as fixtures.

``ROOT`` and ``CONFIGS`` are absolute, so no test depends on the working directory. Processes a test
starts through :func:`spawn` are stopped (by PID) when the test ends, passed or failed.
"""

from __future__ import annotations

import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from filter.sidecar import process

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
CARTPOLE = CONFIGS / "cartpole.yaml"
ARM = CONFIGS / "arm.yaml"


@pytest.fixture
def free_port() -> Callable[[], int]:
    """A function returning a TCP port on 127.0.0.1 that was free a moment ago."""
    return process.free_port


@pytest.fixture
def spawn() -> Iterator[Callable[..., subprocess.Popen]]:
    """``spawn(*args, module="filter.sidecar.service")`` starts ``python -m module args…``; every process
    started is stopped at teardown (SIGTERM, then SIGKILL)."""
    started: list[subprocess.Popen] = []

    def start(*args, module: str = "filter.sidecar.service") -> subprocess.Popen:
        proc = process.spawn(*args, module=module)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        process.stop_process(proc)
