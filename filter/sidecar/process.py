"""Sidecar processes: start one by its module, stop it by its PID, and a sidecar with a connected client."""

from __future__ import annotations

import logging
import socket
import subprocess
import sys
from pathlib import Path

from .client import SafetyFilterClient
from .config import TlsFiles

__all__ = ["SidecarProcess", "free_port", "spawn", "stop_process"]

log = logging.getLogger(__name__)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def spawn(*args: str | Path, module: str = "filter.sidecar.service") -> subprocess.Popen:
    """Start ``python -m <module> ARGS…`` (a sidecar: ``spawn(CONFIG, "--listen", EP)``); stop it with
    :func:`stop_process`."""
    return subprocess.Popen([sys.executable, "-m", module, *map(str, args)])


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> int:
    """Terminate ``proc`` (SIGTERM), wait up to ``timeout`` s, then kill it; returns its exit code."""
    if proc.poll() is None:
        proc.terminate()
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            log.warning("pid %d ignored SIGTERM; killing it", proc.pid)
            proc.kill()
    return proc.wait(timeout)


class SidecarProcess:
    """``safety-filter serve CONFIG ARGS…`` as a subprocess listening on ``endpoint`` (default: a free
    loopback port), with a connected :class:`SafetyFilterClient` (``.client``); as a context manager it
    stops both, the process by its PID. :meth:`close` returns the process's exit code (0: clean)."""

    def __init__(
        self,
        config: str | Path,
        *args: str,
        endpoint: str | None = None,
        tls: TlsFiles | None = None,
        timeout: float = 5.0,
        wait: float = 60.0,
    ):
        self.endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
        self.process = spawn("serve", config, "--listen", self.endpoint, *args, module="filter.sidecar.cli")
        try:
            self.client = SafetyFilterClient(config, self.endpoint, tls=tls, timeout=timeout)
            try:
                self.client.wait(wait)
            except BaseException:
                self.client.close()
                raise
        except BaseException:
            stop_process(self.process)
            raise

    def close(self) -> int:
        self.client.close()
        return stop_process(self.process)

    def __enter__(self) -> SidecarProcess:
        return self

    def __exit__(self, *_exc) -> None:
        code = self.close()
        if code != 0:
            log.warning("sidecar pid %d exited with %d", self.process.pid, code)
