"""Conformance vectors of the wire format: request/reply pairs (hex) for every case a client meets.

``python -m filter.sidecar.vectors CONFIG OUT.json`` runs each case through a fresh
:class:`~filter.sidecar.core.SidecarCore` on a fixed clock (:data:`CLOCK_NS`) and writes, per case, the
request, whether the reply is a binary reply (``ok``) or a JSON error reply, and the reply. A client in
another language checks that it encodes the same requests and decodes the same values from the replies
(floats to a tolerance; ``solve_time_us`` is wall time and differs).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from filter import SafetyFilter, load_config

from .config import service_config
from .core import SidecarCore
from .wire import FLAG_RESET, Reply, WireError, decode_reply, encode_request

CLOCK_NS = 10**12  # the sidecar's monotonic clock while the vectors are made, ns
SENDER = 0x0123456789ABCDEF


def cases(n: int, m: int) -> list[tuple[str, bytes]]:
    """(name, request) in the order they are sent to one sidecar (seqs increase: no case is a replay,
    except the one named so)."""
    x, u = [0.0] * n, [0.0] * m
    x_tilt = [0.0] * (n - 2) + [0.05, 0.0] if n >= 2 else x

    def req(seq, state=x_tilt, command=u, t_ns=CLOCK_NS, flags=0):
        return encode_request(seq, t_ns, state, command, sender=SENDER, flags=flags)

    good = req(1)
    return [
        ("pass", good),
        ("replay", good),
        ("reset", req(2, flags=FLAG_RESET)),
        ("huge_command", req(3, command=[1e3] * m)),
        ("non_finite_command", req(4, command=[math.nan] * m)),
        ("non_finite_state", req(5, state=[math.inf] + x[1:])),
        ("wrong_state_size", req(6, state=x + [0.0])),
        ("wrong_command_size", req(7, command=u + [0.0])),
        ("stale", req(8, t_ns=CLOCK_NS - 10**9)),
        ("length", req(9)[:-1]),
        ("version", bytes([99]) + req(10)[1:]),
        ("kind", req(11)[:1] + bytes([3]) + req(11)[2:]),
        ("empty", b""),
    ]


def decoded(ok: bool, body: bytes, m: int) -> dict:
    """The reply's fields as JSON values (or the error reply's JSON)."""
    if not ok:
        return json.loads(body)
    reply = decode_reply(body, m)
    if isinstance(reply, WireError):
        raise ValueError(f"the sidecar wrote a reply its own decoder refuses: {reply}")
    d = reply.decision
    fields = {k: getattr(reply, k) for k in Reply._fields if k != "decision"}
    return fields | {
        "command": d.command.tolist(),
        "lqr_command": d.lqr_command.tolist(),
        "mode": d.mode.value,
        "reason": d.reason.value,
        "barrier": _finite_or_none(d.barrier),
        "barrier_next": _finite_or_none(d.barrier_next),
        "solver_status": d.solver_status,
    }


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None


def generate(config: str | Path) -> dict:
    """The vectors of ``config`` (a plant YAML): ``{"config", "n", "m", "clock_ns", "cases": [...]}``."""
    cfg = load_config(config)
    core = SidecarCore(SafetyFilter(cfg), service_config(cfg), lambda: CLOCK_NS)
    out = []
    for name, request in cases(core.n, core.m):
        ok, body = core.on_request(request)
        out.append(
            {
                "name": name,
                "request": request.hex(),
                "ok": ok,
                "reply": body.hex(),
                "decoded": decoded(ok, body, core.m),
            }
        )
    return {"config": cfg.plant, "n": core.n, "m": core.m, "clock_ns": CLOCK_NS, "cases": out}


def main(argv: list[str] | None = None) -> int:
    """``python -m filter.sidecar.vectors CONFIG OUT.json``."""
    config, path = (sys.argv[1:] if argv is None else argv)[:2]
    Path(path).write_text(json.dumps(generate(config), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
