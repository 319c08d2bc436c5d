"""Sidecar processes: start one by its module, stop it by its PID, and a sidecar with a connected client."""

from __future__ import annotations

import logging
import random
import socket
import subprocess
import sys
import time
from pathlib import Path

from .client import SafetyFilterClient, SidecarUnavailable
from .config import TlsFiles

__all__ = ["SidecarProcess", "free_port", "spawn", "stop_process"]

log = logging.getLogger(__name__)


EPHEMERAL_RANGE = Path("/proc/sys/net/ipv4/ip_local_port_range")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago, outside the kernel's ephemeral range.

    A client that connects to a port of that range before its server listens can be given that very
    port as its own source port and connect to itself (TCP self-connect); from outside the range the
    kernel never picks it. Without ``/proc`` the range is taken as Linux's default, 32768-60999; where it
    leaves fewer than 1000 ports outside, the kernel chooses."""
    try:
        low, high = map(int, EPHEMERAL_RANGE.read_text().split())
    except (OSError, ValueError):
        low, high = 32768, 60999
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
                self._wait(wait)
            except BaseException:
                self.client.close()
                raise
        except BaseException:
            stop_process(self.process)
            raise

    def _wait(self, wait: float) -> None:
        """Until the sidecar answers (SidecarUnavailable after ``wait`` s), or at once if it exits first."""
        end = time.monotonic() + wait
        while True:
            try:
                self.client.wait(min(1.0, max(0.05, end - time.monotonic())))
                return
            except SidecarUnavailable:
                code = self.process.poll()
                if code is not None:
                    raise SidecarUnavailable(
                        f"the sidecar (pid {self.process.pid}) exited with code {code} before it answered "
                        f"on {self.endpoint}; its error is on stderr"
                    ) from None
                if time.monotonic() >= end:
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
