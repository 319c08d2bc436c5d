"""``safety-filter``: the core's commands (:mod:`filter.cli`) plus the sidecar's ``serve`` and ``ping``."""

from __future__ import annotations

import argparse
import sys

from filter import cli

from . import ping, service

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The whole ``safety-filter`` parser: the core's commands, ``serve`` and ``ping``."""
    parser, sub = cli.build_parser()
    p = sub.add_parser("serve", help="run the filter as a Zenoh sidecar service")
    service.add_serve_arguments(p)
    p.set_defaults(run=service.serve_main)
    p = sub.add_parser("ping", help="round-trip latency to a running sidecar vs a bare Zenoh echo")
    ping.add_ping_arguments(p)
    p.set_defaults(run=ping.ping_main)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The ``safety-filter`` console script."""
    return cli.run(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
