"""The YAML writer of ``swarm compose``: block mappings, flow lists of scalars, JSON-quoted strings.

A compose file needs a small, fixed part of YAML, and writing it here keeps the generator free
of PyYAML and its output byte-for-byte stable (the committed ``compose.yaml`` is compared with
it).  Every string is written as a JSON string, which is a valid YAML double-quoted scalar, so
values such as ``"no"``, ``"on"``, ``"1:2"`` or ``"#"`` keep their meaning.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from typing import Any

__all__ = ["render_yaml"]

_PLAIN_KEY = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*\Z")
_RESERVED = ("true", "false", "null", "yes", "no", "on", "off")


def _scalar(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    raise TypeError(f"cannot write {type(v).__name__} as YAML")


def _key(k: str) -> str:
    return k if _PLAIN_KEY.match(k) and k.lower() not in _RESERVED else json.dumps(k)


def _emit(obj: Any, indent: int, lines: list[str]) -> None:
    pad = "  " * indent
    if isinstance(obj, dict):
        for k, v in obj.items():
            if isinstance(v, dict):
                if v:
                    lines.append(f"{pad}{_key(k)}:")
                    _emit(v, indent + 1, lines)
                else:
                    lines.append(f"{pad}{_key(k)}: {{}}")
            elif isinstance(v, list):
                if all(not isinstance(x, (dict, list)) for x in v):
                    lines.append(f"{pad}{_key(k)}: [{', '.join(_scalar(x) for x in v)}]")
                else:
                    lines.append(f"{pad}{_key(k)}:")
                    _emit(v, indent + 1, lines)
            else:
                lines.append(f"{pad}{_key(k)}: {_scalar(v)}")
    elif isinstance(obj, list):
        for v in obj:
            if isinstance(v, (dict, list)):
                sub: list[str] = []
                _emit(v, indent + 1, sub)
                lines.append(f"{pad}- {sub[0].lstrip()}")
                lines.extend(sub[1:])
            else:
                lines.append(f"{pad}- {_scalar(v)}")
    else:
        lines.append(pad + _scalar(obj))


def render_yaml(doc: dict, header: Sequence[str] = ()) -> str:
    """``doc`` as YAML, after ``header`` as ``#`` comment lines."""
    lines = [f"# {h}" if h else "#" for h in header]
    _emit(doc, 0, lines)
    return "\n".join(lines) + "\n"
