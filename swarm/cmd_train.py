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

__all__ = ["register", "register_autoencoder", "TRAINERS", "expand_argv", "check_team_fits"]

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
        p.set_defaults(func=_team_fits_first(p.get_default("func")))
        _PARSERS[name] = p


def check_team_fits(preset_name: str, n_agents: int) -> None:
    """The training worlds start every robot in the centre clearing (the paper's setting: the
    environments of :mod:`policies.envs` take no ``--spawn``): ``--n-agents`` robots must fit
    there even when every cell outside the clearing is an obstacle, the tightest map
    Algorithm 1 can draw.  :class:`UsageError` (one line) otherwise; an unknown preset is left
    to the trainer's own message."""
    import numpy as np

    from sim.config import PRESETS
    from sim.mapgen import clearing_mask
    from sim.spawn import SpawnConfig, SpawnError, start_positions

    if preset_name not in PRESETS or not isinstance(n_agents, int) or n_agents < 1:
        return
    world = PRESETS[preset_name].world
    tightest = ~clearing_mask((world.size, world.size), int(world.clearing_radius))
    try:
        start_positions(SpawnConfig(), n_agents, tightest, world, np.random.default_rng(0))
    except SpawnError as exc:
        raise UsageError(f"--n-agents {n_agents}: {exc}; every training world starts its robots in the "
                         f"{world.clearing_radius} px centre clearing") from None


def _team_fits_first(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """``run`` after :func:`check_team_fits`, so a team too large for the clearing stops before
    any model or world is built."""

    def checked(ns: argparse.Namespace) -> int:
        check_team_fits(ns.preset, ns.n_agents)
        return run(ns)

    return checked


def register_choice(train_sub: argparse._SubParsersAction) -> None:
    """``swarm train choice`` (flags: :mod:`policies.choice_cli`, one per ``ChoiceArgs`` field)."""
    from policies.choice_cli import register_choice_command

    p = register_choice_command(train_sub)
    run = p.get_default("func")

    def checked(ns: argparse.Namespace) -> int:
        try:
            return run(ns)
        except ValueError as exc:  # arguments that do not fit together
            raise UsageError(str(exc).splitlines()[0]) from None

    p.set_defaults(func=checked)
    _PARSERS["choice"] = p


TRAINERS: list[Callable[[argparse._SubParsersAction], None]] = [register_autoencoder, register_sac, register_choice]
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
