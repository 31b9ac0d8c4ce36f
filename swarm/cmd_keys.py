"""``swarm keys``: make per-robot MAVLink 2 signing keys (one 0600 file per robot)."""

from __future__ import annotations

import argparse

from .args import positive_int
from .cli import UsageError
from .keys import MAX_ROBOT_ID
from .keystore import KeyStoreError, write_keys

__all__ = ["register", "main"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keys", help="make per-robot MAVLink signing keys", description=__doc__)
    p.add_argument("--agents", type=positive_int, required=True, help=f"number of robots (1..{MAX_ROBOT_ID + 1})")
    p.add_argument("--out", required=True, metavar="DIR", help="directory for robot-<id>.key files (created 0700)")
    p.add_argument("--force", action="store_true", help="replace existing key files")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    try:
        paths = write_keys(args.out, args.agents, overwrite=args.force)
    except KeyStoreError as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {len(paths)} signing keys to {args.out} (robot-0.key .. robot-{len(paths) - 1}.key, mode 0600)")
    return 0
