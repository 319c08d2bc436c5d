"""Sidecar processes: start one by its module, stop it by its PID, and a sidecar with a connected client."""

from __future__ import annotations

import logging
import random
import socket
import subprocess
import sys
from pathlib import Path

from .client import SafetyFilterClient
from .config import TlsFiles

__all__ = ["SidecarProcess", "ephemeral_range", "free_port", "spawn", "stop_process"]

log = logging.getLogger(__name__)


EPHEMERAL_RANGE = Path("/proc/sys/net/ipv4/ip_local_port_range")


def ephemeral_range() -> tuple[int, int]:
    """The kernel's ephemeral port range, the ports it picks a connection's source port from (first,
    last); without ``/proc``, Linux's default 32768-60999."""
    try:
        low, high = map(int, EPHEMERAL_RANGE.read_text().split())
    except (OSError, ValueError):
        return 32768, 60999
    return low, high


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago, outside the kernel's :func:`ephemeral_range`.

    A client that connects to a port of that range before its server listens can be given that very
    port as its own source port and connect to itself (TCP self-connect); from outside the range the
    kernel never picks it. Where the range leaves fewer than 1000 ports outside, the kernel chooses."""
    low, high = ephemeral_range()
    candidates = range(20000, low) if low > 21000 else range(high + 1, 65536)
    if len(candidates) < 1000:  # the ephemeral range covers nearly every port: take the kernel's choice
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]
    rng = random.SystemRandom()
    for _ in range(200):
        port = rng.choice(candidates)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError(f"no free TCP port on 127.0.0.1 in {candidates.start}-{candidates.stop - 1}")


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
                self.client.wait(wait, gone=self._exited)
            except BaseException:
                self.client.close()
                raise
        except BaseException:
            stop_process(self.process)
            raise

    def _exited(self) -> str | None:
        """Why the sidecar will never answer: its process has exited (``None`` while it runs)."""
        code = self.process.poll()
        if code is None:
            return None
        return (
            f"the sidecar (pid {self.process.pid}) exited with code {code} before it answered "
            f"on {self.endpoint}; its error is on stderr"
        )

    def close(self) -> int:
        self.client.close()
        return stop_process(self.process)

    def __enter__(self) -> SidecarProcess:
        return self

    def __exit__(self, *_exc) -> None:
        code = self.close()
        if code != 0:
            log.warning("sidecar pid %d exited with %d", self.process.pid, code)
