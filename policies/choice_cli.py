"""``swarm train choice``: the flags of :class:`policies.train_choice.ChoiceArgs`, one per field.

The flags are generated from the dataclass (name, type, default, and the docstring under each
field as its help), so the Python API and the command line share one set of defaults.
Argparse and the standard library only: torch loads when the command runs.
"""

from __future__ import annotations

import argparse
import ast
import inspect
import typing
from dataclasses import fields
from pathlib import Path

from .train_choice import ChoiceArgs

__all__ = ["add_arguments", "args_from_namespace", "register_choice_command", "field_docs"]


def field_docs(cls: type) -> dict[str, str]:
    """The string literal under each field of dataclass ``cls`` (its attribute docstring)."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body  # type: ignore[attr-defined]
    out = {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr) \
                and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str):
            # reST literals read as plain words in a terminal
            # (and argparse formats help with %, so a literal one is doubled)
            out[a.target.id] = " ".join(b.value.value.replace("``", "").replace("%", "%%").split())
    return out


def _list_of(kind: type, name: str):
    def parse(text: str) -> list:
        try:
            return [kind(t) for t in text.split(",") if t.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"--{name}: expected comma-separated {kind.__name__} values, got {text!r}") from None
    return parse


def add_arguments(p: argparse.ArgumentParser) -> None:
    """One ``--flag`` per :class:`ChoiceArgs` field, its default that field's."""
    docs = field_docs(ChoiceArgs)
    hints = typing.get_type_hints(ChoiceArgs)
    defaults = ChoiceArgs()
    for f in fields(ChoiceArgs):
        name = f.name.replace("_", "-")
        default = getattr(defaults, f.name)
        hint = hints[f.name]
        if typing.get_origin(hint) is list:
            kind = typing.get_args(hint)[0]
            p.add_argument(f"--{name}", type=_list_of(kind, name), default=default, metavar="A,B",
                           help=f"{docs.get(f.name, '')} (default: {','.join(map(str, default))})")
        else:
            p.add_argument(f"--{name}", type=hint, default=default, help=f"{docs.get(f.name, '')} (default: {default})")


def args_from_namespace(ns: argparse.Namespace) -> ChoiceArgs:
    """:class:`ChoiceArgs` from parsed flags; ValueError (one line) when they do not fit together."""
    args = ChoiceArgs(**{f.name: getattr(ns, f.name) for f in fields(ChoiceArgs)})
    args.check()
    return args


def _run(ns: argparse.Namespace) -> int:
    from .train_choice import train

    args = args_from_namespace(ns)
    if Path(args.out).resolve().parent == (Path(__file__).resolve().parent / "weights"):
        print(f"note: writing into the shipped weights directory ({args.out})")
    doc = train(args, log=lambda s: print(s, flush=True))
    best = doc["kept_evaluation"]
    print(f"kept {best['name']} after {doc['rl']['transitions']} RL transitions: "
          f"x{best['val_speedup_geo']:.3f} the speed of cost-utility on {len(doc['validation_tasks'])} validation worlds "
          f"({doc['train_seconds']:.0f} s) -> {args.out}")
    return 0


def register_choice_command(train_sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = train_sub.add_parser(
        "choice", help="train the candidate-choice exploration head (clone cost-utility, then evolution strategies)",
        description="Clone cost-utility's waypoint choices into the candidate scorer, improve it on whole episodes "
                    "by evolution strategies, keep the best on validation worlds; writes OUT (JSON) and OUT.png.")
    add_arguments(p)
    p.set_defaults(func=_run)
    return p
