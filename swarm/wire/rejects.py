"""Why an input was rejected, and the counter every node keeps of it.

A decoder raises one :class:`WireError` whose ``kind`` is one of :data:`REJECT_KINDS`; the
nodes (and the MAVLink parser and key parsing, which share the counter) catch it and count it
with a :class:`RejectCounter`, so hostile or broken input is tallied instead of crashing a node.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Iterator

from ..keys import KeyExprError

__all__ = ["REJECT_KINDS", "WireError", "RejectCounter"]

REJECT_KINDS = (
    "too_large",     # over a size limit (message, array, list, string, window)
    "truncated",     # msgpack input ends early
    "extra_data",    # bytes after the message
    "not_msgpack",   # not decodable msgpack (bad byte, bad utf-8, nesting too deep, ...)
    "bad_version",   # missing or unknown schema version
    "bad_type",      # not a map, or a type tag other than the one expected
    "missing_field",
    "bad_field",     # a field of the wrong msgpack type, or an unknown field
    "bad_value",     # out of range / inconsistent (e.g. obstacle outside sensed cells)
    "bad_dtype",
    "bad_shape",
    "not_finite",    # NaN or inf in a float
    "id_mismatch",   # the id in the message is not the id in the key
    "bad_key",       # the key itself is not one of ours (from swarm.keys)
)


class WireError(ValueError):
    """A message that failed validation.  ``kind`` is one of :data:`REJECT_KINDS`."""

    def __init__(self, kind: str, detail: str = "") -> None:
        super().__init__(f"{kind}: {detail}" if detail else kind)
        self.kind = kind
        self.detail = detail


class RejectCounter:
    """Counts rejected inputs per kind and logs the first occurrence of each kind once.

    Shared by every node (MAVLink parser, msgpack decoders, key parsing)::

        rejects = RejectCounter("sim")
        with rejects.guard():            # swallows WireError / KeyExprError, counts them
            frame = decode_sensor(data, expect_id=robot)
            use(frame)                   # skipped when decoding raised

    Thread-safe (a zenoh callback thread may count while the event loop reads).
    """

    def __init__(self, name: str = "swarm", logger: logging.Logger | None = None) -> None:
        self.name = name
        self.log = logger or logging.getLogger(f"swarm.rejects.{name}")
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def count(self, kind: str, detail: str = "", n: int = 1) -> None:
        with self._lock:
            first = kind not in self._counts
            self._counts[kind] = self._counts.get(kind, 0) + n
        if first:
            self.log.warning("%s: rejected input (%s)%s; later %r rejects are only counted",
                             self.name, kind, f": {detail}" if detail else "", kind)

    def reject(self, exc: BaseException) -> None:
        """Count a :class:`WireError` / :class:`~swarm.keys.KeyExprError` (or anything with ``kind``)."""
        self.count(getattr(exc, "kind", type(exc).__name__), getattr(exc, "detail", None) or str(exc))

    @contextlib.contextmanager
    def guard(self) -> Iterator[None]:
        try:
            yield
        except (WireError, KeyExprError) as exc:
            self.reject(exc)

    def __getitem__(self, kind: str) -> int:
        return self._counts.get(kind, 0)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def __repr__(self) -> str:
        return f"RejectCounter({self.name!r}, {self.snapshot()})"
