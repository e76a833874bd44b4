"""The MAVLink sub-command: `snakefly keygen`, a signing key for the SITL and the bridge alike."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    """Add `keygen` to the top-level parser."""
    p = sub.add_parser("keygen", help="write a new MAVLink 2 signing key file (see docs/reliability.md)")
    p.add_argument("path", type=Path, help="key file to create (32 random bytes as hex, mode 0600)")
    p.add_argument("--force", action="store_true", help="replace an existing key file")
    p.set_defaults(func=_cmd_keygen)


def _cmd_keygen(args: argparse.Namespace) -> int:
    from sim.mavlink.signing import create_key_file

    path = create_key_file(args.path, overwrite=args.force)
    print(f"wrote {path} (load it on both sides with --signing-key {path})")
    return 0
