"""The test harness's sub-command: `snakefly faultproxy`, the UDP fault proxy as a process of its own."""

from __future__ import annotations

import argparse

from harness import faultproxy


def register(sub: argparse._SubParsersAction) -> None:
    """Add `faultproxy` to the top-level parser."""
    parser = faultproxy.build_parser()
    p = sub.add_parser("faultproxy", parents=[parser], add_help=False, description=parser.description,
                       help="UDP proxy that injects loss, delay, jitter, duplication, reordering, blackouts")
    p.set_defaults(func=faultproxy.run)
