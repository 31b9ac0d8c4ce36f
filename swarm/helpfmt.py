"""How ``swarm ... --help`` reads: plain text (no reStructuredText markup from the docstrings the
descriptions come from), paragraphs kept, indented blocks and lists kept as written, and
every option's default shown."""

from __future__ import annotations

import argparse
import re
import textwrap

__all__ = ["HelpFormatter", "VersionAction", "plain_text"]

_ROLE = re.compile(r":[a-z]+:`~?([^`<]*?)\s*(?:<[^`>]*>)?`")
_LITERAL = re.compile(r"``([^`]+)``")
_NO_HELP = "\x00"
"""Stands for "no help text" on an option that has a default to show (argparse skips an
option's help line when its help strips to nothing)."""


def plain_text(text: str) -> str:
    """``text`` without reStructuredText inline markup: ````code```` -> ``code``,
    ``:class:`~pkg.mod.Name``` -> ``Name``, ``:func:`pkg.f``` -> ``pkg.f``,
    ``:ref:`label <target>``` -> ``label``."""

    def role(m: re.Match) -> str:
        name = m.group(1).strip()
        whole = m.group(0)
        return name.rsplit(".", 1)[-1] if "`~" in whole else name

    return _LITERAL.sub(r"\1", _ROLE.sub(role, text))


_SAYS_DEFAULT = re.compile(r"\bdefault\b", re.IGNORECASE)


def _shows_default(action: argparse.Action) -> bool:
    if not action.option_strings or action.nargs == 0:
        return False  # positionals, flags (store_true / store_false), --help, --version
    if action.help and action.help != _NO_HELP and _SAYS_DEFAULT.search(action.help):
        return False  # the help text already says what the default is, in its own words
    return action.default not in (None, "", argparse.SUPPRESS) and action.default != []


class HelpFormatter(argparse.HelpFormatter):
    """Plain-text paragraphs and ``(default: X)`` after every option that has one."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        blocks = re.split(r"\n\s*\n", textwrap.dedent(plain_text(text)).strip("\n"))
        out = []
        for block in blocks:
            lines = block.splitlines()
            literal = any(ln[:1].isspace() or ln.lstrip().startswith(("- ", "* ")) for ln in lines)
            if literal:
                out.append("\n".join(indent + ln for ln in lines))
            else:
                out.append(textwrap.fill(" ".join(ln.strip() for ln in lines), width,
                                         initial_indent=indent, subsequent_indent=indent))
        return "\n\n".join(out)

    def _split_lines(self, text: str, width: int) -> list[str]:
        return textwrap.wrap(" ".join(plain_text(text).split()), width)

    def _format_action(self, action: argparse.Action) -> str:
        if not action.help and _shows_default(action):
            action = argparse.Action(action.option_strings, action.dest, nargs=action.nargs, default=action.default,
                                     # typeshed's Action.__init__ leaves out the registry name (str) that
                                     # the Action.type attribute may hold (argparse stores it as given)
                                     type=action.type,  # type: ignore[arg-type]
                                     choices=action.choices, required=action.required,
                                     help=_NO_HELP, metavar=action.metavar)
        return super()._format_action(action)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = "" if action.help == _NO_HELP else (action.help or "").strip()
        if "%(default)" not in text and _shows_default(action):
            text = f"{text} (default: %(default)s)".strip()
        return text


class VersionAction(argparse.Action):
    """``--version``: print ``version`` as one unwrapped line and exit 0 (argparse's own
    version action wraps it to the terminal width)."""

    def __init__(self, option_strings: list[str], version: str = "", dest: str = argparse.SUPPRESS,
                 default: str = argparse.SUPPRESS, help: str = "print the version and exit") -> None:
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0, help=help)
        self.version = version

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(self.version)
        parser.exit(0)
