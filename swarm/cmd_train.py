"""``swarm train <what>``: training commands for the learned parts.

``swarm train autoencoder --preset small|paper [--epochs E] [--batch B] [--resume] --out PATH``

Every trainer also reads ``--config FILE.toml`` (:mod:`policies.train_config`): the file's keys
are its flags, and flags typed beside it override them.

Each trainer is one ``register_<what>(train_subparsers)`` function listed in
:data:`TRAINERS`; add another (``navigation``, ``exploration``) by writing its function and
appending it there.  Torch is imported only when a command runs, so ``swarm --help`` stays fast.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

from .errors import UsageError

__all__ = ["register", "register_autoencoder", "TRAINERS", "expand_argv"]

_PARSERS: dict[str, argparse.ArgumentParser] = {}
"""``swarm train <what>`` parsers by name, for :func:`expand_argv`."""

CONFIG_HELP = "TOML file of this command's flags (keys = flag names); flags given here override its keys"


def _run_autoencoder(args: argparse.Namespace) -> int:
    from policies.train_autoencoder import args_from_namespace, train

    try:
        targs = args_from_namespace(args)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    try:
        meta = train(targs, log=lambda s: print(s, flush=True))
    except (FileNotFoundError, ValueError) as exc:  # --resume without / with a foreign checkpoint
        raise UsageError(str(exc).splitlines()[0]) from None
    full = meta["metrics"].get("full", {})
    if full:
        print(f"held-out full maps: pixel accuracy {full['pixel_accuracy']:.4f}, obstacle IoU {full['iou']:.4f}")
    return 0


def register_autoencoder(train_sub: argparse._SubParsersAction) -> None:
    """``swarm train autoencoder`` (flags: :func:`policies.train_autoencoder.add_arguments`)."""
    from policies.train_autoencoder import add_arguments  # argparse only, no torch

    p = train_sub.add_parser(
        "autoencoder",
        help="train the map autoencoder (paper Sec. 4)",
        description="Train the map autoencoder on generated and partial self maps; writes PATH and PATH.json.",
    )
    add_arguments(p)
    p.set_defaults(func=_run_autoencoder)
    _PARSERS["autoencoder"] = p


def register_sac(sub: argparse._SubParsersAction) -> None:
    """``swarm train navigation|exploration`` (policies.sac.cli; torch loads when run)."""
    from policies.sac.cli import register_sac_commands

    for name, p in register_sac_commands(sub).items():
        _PARSERS[name] = p


TRAINERS: list[Callable[[argparse._SubParsersAction], None]] = [register_autoencoder, register_sac]
"""One registration function per ``swarm train`` subcommand."""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("train", help="train a learned part (autoencoder, ...)", description=__doc__.splitlines()[0])
    train_sub = parser.add_subparsers(dest="train_target", required=True, metavar="WHAT")
    for fn in TRAINERS:
        fn(train_sub)
    for p in _PARSERS.values():
        p.add_argument("--config", metavar="FILE.toml", default=None, help=CONFIG_HELP)


def expand_argv(argv: list[str]) -> list[str]:
    """``swarm train WHAT --config FILE ...``: the file's flags put in before the typed ones.
    Other command lines come back as they are.  ValueError (one line) on a bad file."""
    if len(argv) < 2 or argv[0] != "train" or argv[1] not in _PARSERS:
        return argv
    from policies.train_config import expand_config

    return argv[:2] + expand_config(argv[2:], _PARSERS[argv[1]])
