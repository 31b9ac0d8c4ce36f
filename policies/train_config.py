"""Training configs: a TOML file of command-line flags, read before the flags themselves.

``swarm train autoencoder|navigation|exploration --config FILE.toml [flags]``: the file is a
flat table whose keys are the command's long flags without the dashes (``bc-steps = 2000``;
``bc_steps`` is the same key), values as TOML types (a list is passed comma-joined, ``true`` on
a switch turns it on).  Its flags are placed before the ones typed, so a typed flag overrides
a key.  Unknown keys, tables and switches given a non-boolean are one-line errors naming the
file and the key.  ``policies/configs/`` holds the file that reproduces each shipped weights
file (tested against the weights' own metadata).

Argparse only (no torch), so that ``swarm --help`` stays fast.
"""

from __future__ import annotations

import argparse
import tomllib
from collections.abc import Sequence
from pathlib import Path

__all__ = ["config_argv", "expand_config", "CONFIG_FLAG"]

CONFIG_FLAG = "--config"


def _options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """Long option name without dashes -> its action."""
    out = {}
    for action in parser._actions:
        for opt in action.option_strings:
            if opt.startswith("--"):
                out[opt[2:]] = action
    return out


def config_argv(path: str | Path, parser: argparse.ArgumentParser) -> list[str]:
    """The flags ``FILE.toml`` stands for, checked against ``parser``'s options.

    Raises ValueError (one line) on an unreadable file, an unknown key or a bad value."""
    path = Path(path)
    try:
        table = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{CONFIG_FLAG}: no file {path}") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{CONFIG_FLAG} {path}: not a readable TOML file ({exc})") from None
    options = _options(parser)
    argv: list[str] = []
    for key, value in table.items():
        name = key.replace("_", "-")
        action = options.get(name)
        if name in ("config", "help") or action is None:
            known = ", ".join(sorted(k for k in options if k not in ("config", "help")))
            raise ValueError(f"{CONFIG_FLAG} {path}: unknown key {key!r} (known: {known})")
        if isinstance(value, dict):
            raise ValueError(f"{CONFIG_FLAG} {path}: key {key!r} is a table; give the flag's value")
        switch = action.nargs == 0
        if switch:
            if not isinstance(value, bool):
                raise ValueError(f"{CONFIG_FLAG} {path}: key {key!r} is a switch: give true or false, not {value!r}")
            if value:
                argv.append(f"--{name}")
            continue
        if isinstance(value, bool):
            raise ValueError(f"{CONFIG_FLAG} {path}: key {key!r} takes a value, not {value!r}")
        text = ",".join(str(v) for v in value) if isinstance(value, list) else str(value)
        argv += [f"--{name}", text]
    return argv


def _config_value(argv: Sequence[str]) -> tuple[int, int, str] | None:
    """(start, end, path) of the ``--config PATH`` / ``--config=PATH`` tokens, if any."""
    for i, tok in enumerate(argv):
        if tok == CONFIG_FLAG:
            if i + 1 >= len(argv):
                raise ValueError(f"{CONFIG_FLAG} needs a FILE.toml")
            return i, i + 2, argv[i + 1]
        if tok.startswith(CONFIG_FLAG + "="):
            return i, i + 1, tok.split("=", 1)[1]
    return None


def expand_config(argv: Sequence[str], parser: argparse.ArgumentParser) -> list[str]:
    """``argv`` (the subcommand's own arguments) with ``--config FILE`` replaced by the file's
    flags, placed first so that the typed ones win."""
    argv = list(argv)
    found = _config_value(argv)
    if found is None:
        return argv
    start, end, path = found
    rest = argv[:start] + argv[end:]
    return config_argv(path, parser) + rest
