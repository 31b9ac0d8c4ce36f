"""The ``swarm`` command line.

Each subcommand lives in its own ``swarm/cmd_<name>.py`` module exposing
``register(subparsers) -> None``, which adds its parser and sets ``func`` to a callable
``func(args) -> int``.  Errors the user can fix (bad arguments, unreadable files) raise
:class:`swarm.errors.UsageError` and end as one line on stderr with exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import Any, NoReturn

from .errors import UsageError
from .helpfmt import HelpFormatter, VersionAction

__all__ = ["main", "COMMAND_MODULES", "version_line"]

COMMAND_MODULES = [
    "swarm.cmd_mapgen",
    "swarm.cmd_run",
    "swarm.cmd_eval",
    "swarm.cmd_train",
    "swarm.cmd_nodes",
    "swarm.cmd_faults",
    "swarm.cmd_telemetry",
    "swarm.cmd_compose",
    "swarm.cmd_collect",
    "swarm.cmd_keys",
    "swarm.cmd_figures",
    "swarm.cmd_replay",
]


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (no usage dump), exit code 2, and whose
    help is plain text with every default shown (:class:`swarm.helpfmt.HelpFormatter`)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs["formatter_class"] = HelpFormatter
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="swarm", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action=VersionAction, version=version_line())
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # subcommand not built (yet) in this checkout
                continue
            raise
        module.register(sub)
    return parser


def version_line() -> str:
    """``swarm-explore 0.1.0 (Python 3.11.7, torch 2.13.0, eclipse-zenoh 1.x)``: what a bug
    report needs; versions come from the installed distributions' metadata."""
    import platform
    from importlib import metadata

    def ver(dist: str) -> str:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return "not installed"

    deps = ", ".join(f"{d} {ver(d)}" for d in ("torch", "eclipse-zenoh", "pymavlink", "stable-baselines3"))
    return f"swarm-explore {ver('swarm-explore')} (Python {platform.python_version()}, {deps})"


def _expand(argv: list[str]) -> list[str]:
    """Let each command module rewrite its own command line first (``expand_argv``: e.g. a
    ``--config FILE`` standing for flags)."""
    for name in COMMAND_MODULES:
        module = sys.modules.get(name)
        hook = getattr(module, "expand_argv", None)
        if callable(hook):
            argv = hook(argv)
    return argv


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    words = list(sys.argv[1:] if argv is None else argv)
    try:
        words = _expand(words)
    except ValueError as exc:
        print(f"swarm {words[0] if words else ''}: error: {exc}", file=sys.stderr)
        return 2
    args = parser.parse_args(words)
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"swarm {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"swarm {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
