"""Who listens to each robot's MAVLink downlink (the sim puts it only for them)."""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

from ..transport import Bridge, direct_callback

__all__ = ["DownlinkWatch"]


class DownlinkWatch:
    """Whether some subscriber anywhere matches each robot's ``robot/<id>/mavlink/down``.

    The MAVLink downlink is for ground stations; nobody else needs it (the sensor frame carries
    each robot's exact state), so the sim builds and puts a robot's frames only while
    :attr:`wanted` says so.  A zenoh matching listener per key keeps the flag (its callback runs
    on zenoh's thread and only sets it), so a subscriber that appears mid-run gets frames from
    the next tick on.  ``keys[r]`` is robot r's downlink key.
    """

    def __init__(self, bridge: Bridge, keys: Sequence[str]) -> None:
        self.wanted = [False] * len(keys)
        self._lock = threading.Lock()
        self._listeners = []
        for r, key in enumerate(keys):
            pub = bridge.publisher(key)
            self._listeners.append(pub.declare_matching_listener(direct_callback(self._setter(r))))
            # read after declaring, under the lock: a change the listener reports later wins
            with self._lock:
                status = pub.matching_status
                self.wanted[r] = bool(getattr(status, "matching", status))

    def _setter(self, r: int) -> Callable[[object], None]:
        def on_status(status: object) -> None:
            with self._lock:
                self.wanted[r] = bool(getattr(status, "matching", status))
        return on_status

    def close(self) -> None:
        for listener in self._listeners:
            try:
                listener.undeclare()
            except Exception:  # noqa: BLE001 - the session or its publisher is gone already
                pass
        self._listeners.clear()
