"""Benchmark worker processes: their set-up, and their exit when the parent dies.

A pool worker blocks on the pool's call-queue pipe, whose write end every worker also holds, so it never
sees end-of-file when the parent is killed (SIGKILL skips every clean-up), and multiprocessing's resource
tracker, whose pipe the workers hold too, waits for them. :func:`init_worker` therefore ties each worker
to its parent: on Linux the kernel sends it SIGTERM when the parent dies (``prctl(PR_SET_PDEATHSIG)``),
and on every platform a daemon thread watches the parent's pid; either way the worker stops its own child
processes (the sidecar subprocess of a ``sidecar`` episode) by pid and exits. Once the workers
are gone the resource tracker sees end-of-file and exits as well.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import signal
import sys
import threading

import psutil

__all__ = ["init_worker", "watch_parent"]

log = logging.getLogger(__name__)

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
POLL_S = 0.2
"""How often the watcher thread checks the parent's pid, s."""


def _stop_children() -> None:
    try:
        children = psutil.Process().children(recursive=True)
    except psutil.Error:
        return
    for child in children:
        try:
            child.kill()
        except psutil.Error:
            pass


def _exit() -> None:
    _stop_children()
    os._exit(1)


def _watch(parent: int) -> None:
    while os.getppid() == parent:
        threading.Event().wait(POLL_S)
    _exit()


def watch_parent(parent: int) -> None:
    """Exit this process (after killing its own children) as soon as ``parent`` is no longer its parent."""
    if sys.platform.startswith("linux"):
        # the signal goes to this process when the *thread* that created it exits: ProcessPoolExecutor
        # starts workers from the thread that submits, the main thread here, so it means the parent's death
        signal.signal(signal.SIGTERM, lambda signum, frame: _exit())
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
            log.warning("prctl(PR_SET_PDEATHSIG) failed: errno %d", ctypes.get_errno())
    if os.getppid() != parent:  # died before the signal was armed
        _exit()
    threading.Thread(target=_watch, args=(parent,), name="watch-parent", daemon=True).start()


def init_worker(parent: int) -> None:
    """Pool initializer: tie the worker to ``parent``, one thread per library, warnings-only logging."""
    watch_parent(parent)
    os.environ["OMP_NUM_THREADS"] = "1"  # before torch is imported: on shared cores more threads spin
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
