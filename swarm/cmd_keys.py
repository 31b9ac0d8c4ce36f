"""``swarm keys``: make per-robot MAVLink 2 signing keys (one 0600 file per robot).

    swarm keys --agents 6 --out keys/                          random keys
    swarm keys --agents 6 --out keys/ --passphrase WORD        MAVProxy's key of WORD, every robot
    swarm keys --agents 6 --out keys/ --passphrase 'r{id}-x'   r0-x, r1-x, ...: one key per robot

A passphrase key is what MAVProxy's ``signing setup WORD`` makes: SHA-256 of the ASCII
passphrase.  A passphrase on the command line is visible to other local users (``ps``).
"""

from __future__ import annotations

import argparse

from .args import positive_int
from .errors import UsageError
from .keys import MAX_ROBOT_ID
from .keystore import KeyStoreError, write_keys

__all__ = ["register", "main"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keys", help="make per-robot MAVLink signing keys", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=positive_int, required=True, help=f"number of robots (1..{MAX_ROBOT_ID + 1})")
    p.add_argument("--out", required=True, metavar="DIR", help="directory for robot-<id>.key files (created 0700)")
    p.add_argument("--force", action="store_true", help="replace existing key files")
    p.add_argument("--passphrase", default=None, metavar="TEXT",
                   help="derive the keys from TEXT as MAVProxy's `signing setup TEXT` does (one ASCII word); "
                        "{id} in TEXT is replaced by each robot's id (default: random keys)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    try:
        paths = write_keys(args.out, args.agents, overwrite=args.force, passphrase=args.passphrase)
    except KeyStoreError as exc:
        raise UsageError(str(exc)) from None
    kind = "random" if args.passphrase is None else "from the passphrase"
    print(f"wrote {len(paths)} signing keys to {args.out} ({kind}; "
          f"robot-0.key .. robot-{len(paths) - 1}.key, mode 0600)")
    return 0
