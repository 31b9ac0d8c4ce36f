"""Zenoh sessions for the distributed runtime, and the bridge from zenoh callbacks to asyncio.

Configuration (:class:`TransportSettings`, :func:`settings_from`, :func:`build_config`)
    Default: **peer** mode, listening on ``tcp/127.0.0.1:0`` (an ephemeral loopback port),
    connecting to the endpoints given, **multicast scouting off**.  Zenoh peers do not forward for
    each other: every peer must listen somewhere reachable, and gossip (on by default) lets peers
    that connected to one common peer find and connect to each other directly.  A peer that does
    not listen only hears the peers it connected to itself.
    Sources, strongest first: explicit keyword arguments, command-line flags
    (:func:`add_transport_args`: ``--zenoh-mode``, ``--connect``, ``--listen``, ``--zenoh-config``),
    environment (``SWARM_ZENOH_MODE``, ``SWARM_ZENOH_CONNECT``, ``SWARM_ZENOH_LISTEN`` as
    comma-separated endpoints, ``SWARM_ZENOH_CONFIG`` a file), a json5 zenoh config file, then the
    defaults above.  What the file sets is kept unless a stronger source overrides it.
    ``client`` mode needs ``--connect`` (a router); ``router`` mode listens on
    ``tcp/127.0.0.1:7447`` unless told otherwise.  With a non-loopback connect endpoint a peer
    listens on ``tcp/0.0.0.0:0`` instead, so peers on other hosts can reach it.

Sessions (:func:`open_session`)
    A ``with`` block; open it inside the process that uses it, after any fork (zenoh runs its own
    threads; a forked child inherits a dead copy).  :class:`Bridge` refuses to work in a process
    other than the one that made it.

Bridge (:class:`Bridge`)
    Subscriber callbacks run on zenoh's threads: they only copy the key and the payload bytes into
    a deque and, when no wake-up is pending, schedule one drain with
    ``loop.call_soon_threadsafe``; the drain moves everything into the inbox's ``asyncio.Queue``
    in arrival order.  Publishers are declared once per key and cached.  Liveliness tokens and a
    liveliness subscriber (join / leave events, current tokens first) complete it.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import ipaddress
import json
import logging
import os
import re
import socket
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

__all__ = [
    "ENV_MODE",
    "ENV_CONNECT",
    "ENV_LISTEN",
    "ENV_CONFIG",
    "MODES",
    "TransportError",
    "TransportSettings",
    "settings_from",
    "add_transport_args",
    "build_config",
    "open_session",
    "free_tcp_port",
    "tcp_endpoint",
    "Received",
    "AliveEvent",
    "Inbox",
    "Bridge",
]

log = logging.getLogger("swarm.transport")

ENV_MODE = "SWARM_ZENOH_MODE"
ENV_CONNECT = "SWARM_ZENOH_CONNECT"
ENV_LISTEN = "SWARM_ZENOH_LISTEN"
ENV_CONFIG = "SWARM_ZENOH_CONFIG"
MODES = ("peer", "client", "router")

LOOPBACK_LISTEN = "tcp/127.0.0.1:0"
ANY_LISTEN = "tcp/0.0.0.0:0"
ROUTER_LISTEN = "tcp/127.0.0.1:7447"
# faster than zenoh's default (1 s, x2, 4 s): robots started before the hub join within ~0.1-1 s
FAST_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}

_ENDPOINT = re.compile(r"[a-z][a-z0-9-]*/\S+\Z")


class TransportError(Exception):
    """Settings that cannot work, or a session that cannot open; the message says why."""


# --------------------------------------------------------------------------------------------
# settings


@dataclass(frozen=True)
class TransportSettings:
    """Where this process meets the others.  ``None`` = not given (file or default decides)."""

    mode: str | None = None
    connect: tuple[str, ...] | None = None
    listen: tuple[str, ...] | None = None
    config_file: str | None = None
    multicast_scouting: bool | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise TransportError(f"zenoh mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        for name in ("connect", "listen"):
            eps = getattr(self, name)
            if eps is None:
                continue
            if isinstance(eps, str):
                eps = (eps,)
            eps = tuple(eps)
            for ep in eps:
                if not isinstance(ep, str) or not _ENDPOINT.match(ep):
                    raise TransportError(f"bad zenoh {name} endpoint {ep!r} (expected e.g. tcp/127.0.0.1:7447)")
            object.__setattr__(self, name, eps)

    def describe(self) -> dict:
        """JSON-able summary (for ``endpoints.json`` and logs)."""
        return {"mode": self.mode or "peer", "connect": list(self.connect or ()), "listen": list(self.listen or ()),
                "config_file": self.config_file, "multicast_scouting": bool(self.multicast_scouting)}


def _split(text: str | None) -> tuple[str, ...] | None:
    if text is None or not text.strip():
        return None
    return tuple(p.strip() for p in text.split(",") if p.strip())


def settings_from(args: argparse.Namespace | None = None, env: Mapping[str, str] | None = None,
                  **explicit: Any) -> TransportSettings:
    """Merge keyword arguments > ``args`` (from :func:`add_transport_args`) > ``env`` (default
    ``os.environ``) into settings.  Keywords: ``mode``, ``connect``, ``listen``, ``config_file``,
    ``multicast_scouting``."""
    env = os.environ if env is None else env
    layers: list[dict[str, Any]] = [
        {
            "mode": env.get(ENV_MODE) or None,
            "connect": _split(env.get(ENV_CONNECT)),
            "listen": _split(env.get(ENV_LISTEN)),
            "config_file": env.get(ENV_CONFIG) or None,
        }
    ]
    if args is not None:
        layers.append({
            "mode": getattr(args, "zenoh_mode", None),
            "connect": tuple(getattr(args, "connect", None) or ()) or None,
            "listen": tuple(getattr(args, "listen", None) or ()) or None,
            "config_file": getattr(args, "zenoh_config", None),
        })
    unknown = set(explicit) - {"mode", "connect", "listen", "config_file", "multicast_scouting"}
    if unknown:
        raise TypeError(f"unknown transport settings: {', '.join(sorted(unknown))}")
    layers.append(explicit)
    merged: dict[str, Any] = {}
    for layer in layers:
        for k, v in layer.items():
            if v is not None:
                merged[k] = v
    return TransportSettings(**merged)


def add_transport_args(parser: argparse.ArgumentParser) -> None:
    """``--zenoh-mode``, ``--connect ENDPOINT`` (repeatable), ``--listen ENDPOINT`` (repeatable),
    ``--zenoh-config FILE``; read them back with ``settings_from(args)``."""
    g = parser.add_argument_group("zenoh transport")
    g.add_argument("--zenoh-mode", choices=MODES, default=None,
                   help=f"session mode (default: peer; env {ENV_MODE})")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; env {ENV_CONNECT})")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:0; env {ENV_LISTEN})")
    g.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help=f"json5 zenoh config file, overridden by the flags above (env {ENV_CONFIG})")


def _is_loopback(endpoint: str) -> bool:
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "udp", "tls", "quic", "ws"):
        return True  # unix sockets, pipes: local by nature
    host = rest.split("#", 1)[0]
    host = host.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: assume another machine


_DEFAULT_CONFIG: zenoh.Config | None = None


def _is_unset(cfg: zenoh.Config, key: str) -> bool:
    global _DEFAULT_CONFIG
    if _DEFAULT_CONFIG is None:
        _DEFAULT_CONFIG = zenoh.Config()
    return cfg.get_json(key) == _DEFAULT_CONFIG.get_json(key)


def build_config(settings: TransportSettings | None = None) -> zenoh.Config:
    """A :class:`zenoh.Config` for ``settings`` (default: :func:`settings_from` with no args)."""
    s = settings_from() if settings is None else settings
    if s.config_file:
        path = Path(s.config_file)
        if not path.is_file():
            raise TransportError(f"zenoh config file {path} does not exist")
        try:
            cfg = zenoh.Config.from_file(str(path))
        except Exception as exc:
            raise TransportError(f"zenoh config file {path} is not valid: {exc}") from None
    else:
        cfg = zenoh.Config()
    try:
        if s.mode is not None or _is_unset(cfg, "mode"):
            cfg.insert_json5("mode", json.dumps(s.mode or "peer"))
        mode = json.loads(cfg.get_json("mode"))
        if s.multicast_scouting is not None or _is_unset(cfg, "scouting/multicast/enabled"):
            cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(s.multicast_scouting)))
        if s.connect is not None:
            cfg.insert_json5("connect/endpoints", json.dumps(list(s.connect)))
        connect = json.loads(cfg.get_json("connect/endpoints"))
        connect_list = connect if isinstance(connect, list) else connect.get(mode, []) if isinstance(connect, dict) else []
        if s.listen is not None:
            cfg.insert_json5("listen/endpoints", json.dumps(list(s.listen)))
        elif _is_unset(cfg, "listen/endpoints"):
            if mode == "peer":
                remote = any(not _is_loopback(ep) for ep in connect_list)
                cfg.insert_json5("listen/endpoints", json.dumps([ANY_LISTEN if remote else LOOPBACK_LISTEN]))
            elif mode == "router":
                cfg.insert_json5("listen/endpoints", json.dumps([ROUTER_LISTEN]))
            else:
                cfg.insert_json5("listen/endpoints", "[]")
        if _is_unset(cfg, "connect/retry"):
            cfg.insert_json5("connect/retry", json.dumps(FAST_RETRY))
        multicast = json.loads(cfg.get_json("scouting/multicast/enabled"))
    except TransportError:
        raise
    except Exception as exc:
        raise TransportError(f"cannot build the zenoh config: {exc}") from None
    if mode == "client" and not connect_list and not multicast:
        raise TransportError("zenoh client mode needs a router to connect to (--connect or "
                             f"{ENV_CONNECT}), since multicast scouting is off")
    return cfg


# --------------------------------------------------------------------------------------------
# sessions


_OPENED_IN: dict[int, int] = {}  # id(session) -> pid that opened it


@contextlib.contextmanager
def open_session(settings: TransportSettings | zenoh.Config | None = None) -> Iterator[zenoh.Session]:
    """Open a zenoh session for the ``with`` block and close it after (even on errors)."""
    cfg = settings if isinstance(settings, zenoh.Config) else build_config(settings)
    try:
        session = zenoh.open(cfg)
    except Exception as exc:
        raise TransportError(f"cannot open a zenoh session: {exc}") from None
    _OPENED_IN[id(session)] = os.getpid()
    try:
        yield session
    finally:
        _OPENED_IN.pop(id(session), None)
        try:
            session.close()
        except Exception as exc:  # pragma: no cover - closing twice, or a dead runtime
            log.debug("closing the zenoh session: %s", exc)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (the OS picks; a small race remains)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def tcp_endpoint(port: int, host: str = "127.0.0.1") -> str:
    return f"tcp/{host}:{int(port)}"


# --------------------------------------------------------------------------------------------
# asyncio bridge


@dataclass(frozen=True)
class Received:
    """One sample: its concrete key, a private copy of the payload, ``put`` or ``delete``."""

    key: str
    payload: bytes
    kind: str = "put"


@dataclass(frozen=True)
class AliveEvent:
    """A liveliness token appeared (``alive=True``) or vanished (``alive=False``)."""

    key: str
    alive: bool


def direct_callback(fn: Callable[[Any], None]) -> Any:
    """``fn`` as a zenoh callback run on zenoh's own network thread (``indirect=False``), not
    relayed through an extra Python thread per subscriber: one thread hand-off less per
    message, measured ~12 % less CPU per agent process in ``bench/middleware.py`` (N = 20).
    Our callbacks only copy the payload and schedule it on the event loop, so they never block
    zenoh's thread."""
    return zenoh.handlers.Callback(fn, indirect=False)


class Inbox:
    """What a subscription delivers, in arrival order, in the event loop.

    ``await inbox.get()``, ``inbox.get_nowait()`` or ``async for item in inbox``.  ``maxsize``
    > 0 bounds the queue; when full the *oldest* item is dropped (real-time "latest wins") and
    counted in ``dropped``.  ``close()`` undeclares the subscriber.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, maxsize: int = 0, name: str = "") -> None:
        self.loop = loop
        self.name = name
        self.queue: asyncio.Queue = asyncio.Queue(maxsize)
        self.dropped = 0
        self.received = 0
        self._pending: collections.deque = collections.deque()
        self._scheduled = False
        self._closed = False
        self._subscriber: Any = None

    # called on zenoh's thread: keep it tiny
    def _push(self, item: Any) -> None:
        self._pending.append(item)
        if not self._scheduled:
            self._scheduled = True
            try:
                self.loop.call_soon_threadsafe(self._drain)
            except RuntimeError:  # the loop is closed: nobody will read this any more
                self._pending.clear()
                self.dropped += 1

    # runs in the loop
    def _drain(self) -> None:
        self._scheduled = False
        pending, queue = self._pending, self.queue
        while pending:
            item = pending.popleft()
            self.received += 1
            if queue.full():
                queue.get_nowait()
                self.dropped += 1
            queue.put_nowait(item)

    async def get(self) -> Any:
        return await self.queue.get()

    def get_nowait(self) -> Any:
        """Next item or raises :class:`asyncio.QueueEmpty`."""
        return self.queue.get_nowait()

    def drain_nowait(self) -> list:
        """Everything queued right now (possibly nothing)."""
        out = []
        while True:
            try:
                out.append(self.queue.get_nowait())
            except asyncio.QueueEmpty:
                return out

    def qsize(self) -> int:
        return self.queue.qsize()

    def __aiter__(self) -> Inbox:
        return self

    async def __anext__(self) -> Any:
        return await self.queue.get()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._subscriber is not None:
            try:
                self._subscriber.undeclare()
            except Exception as exc:  # session already closed
                log.debug("undeclaring %s: %s", self.name, exc)


class Bridge:
    """Zenoh <-> asyncio for one session, in the process (and event loop) that opened it.

    Make it inside the running loop (``Bridge(session)`` in a coroutine) or pass ``loop``.
    ``close()`` undeclares everything it declared; closing the session does too.
    """

    def __init__(self, session: zenoh.Session, loop: asyncio.AbstractEventLoop | None = None,
                 congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.BLOCK,
                 express: bool = True) -> None:
        self.session = session
        self.loop = loop if loop is not None else asyncio.get_running_loop()
        self.pid = os.getpid()
        opened = _OPENED_IN.get(id(session))
        if opened is not None and opened != self.pid:
            raise RuntimeError(f"this zenoh session was opened in process {opened}, not here ({self.pid}): "
                               "open sessions after fork, in the process that uses them")
        self.congestion_control = congestion_control
        self.express = express
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._inboxes: list[Inbox] = []
        self._tokens: list[Any] = []

    def _check_process(self) -> None:
        if os.getpid() != self.pid:
            raise RuntimeError(f"Bridge made in process {self.pid} used in process {os.getpid()} (after fork?)")

    # ---- receiving ------------------------------------------------------------------------
    def subscribe(self, key_expr: str, maxsize: int = 0) -> Inbox:
        """Samples on ``key_expr`` (wildcards allowed) as :class:`Received` items."""
        self._check_process()
        inbox = Inbox(self.loop, maxsize, name=key_expr)
        push = inbox._push
        put_kind = zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            push(Received(str(sample.key_expr), sample.payload.to_bytes(),
                          "put" if sample.kind == put_kind else "delete"))

        inbox._subscriber = self.session.declare_subscriber(key_expr, direct_callback(on_sample))
        self._inboxes.append(inbox)
        return inbox

    def watch_alive(self, key_expr: str, history: bool = True, maxsize: int = 0) -> Inbox:
        """Liveliness changes under ``key_expr`` as :class:`AliveEvent` items; with ``history``
        the tokens alive right now come first (as ``alive=True``)."""
        self._check_process()
        inbox = Inbox(self.loop, maxsize, name=f"alive:{key_expr}")
        push = inbox._push
        put_kind = zenoh.SampleKind.PUT

        def on_change(sample: zenoh.Sample) -> None:
            push(AliveEvent(str(sample.key_expr), sample.kind == put_kind))

        inbox._subscriber = self.session.liveliness().declare_subscriber(key_expr, on_change, history=history)
        self._inboxes.append(inbox)
        return inbox

    # ---- sending ----------------------------------------------------------------------------
    def publisher(self, key: str) -> zenoh.Publisher:
        """The publisher of ``key``, declared on first use."""
        pub = self._publishers.get(key)
        if pub is None:
            self._check_process()
            pub = self.session.declare_publisher(key, congestion_control=self.congestion_control, express=self.express)
            self._publishers[key] = pub
        return pub

    def put(self, key: str, payload: bytes | bytearray | memoryview) -> None:
        """Publish ``payload`` on ``key`` through its (cached) publisher."""
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.publisher(key)
        pub.put(payload)

    def has_subscribers(self, key: str) -> bool:
        """Whether some subscriber anywhere matches ``key`` (declares its publisher)."""
        status = self.publisher(key).matching_status  # a MatchingStatus object (not a bool) in 1.x
        return bool(getattr(status, "matching", status))

    async def wait_subscribers(self, keys: Sequence[str], timeout: float = 10.0, poll: float = 0.01) -> bool:
        """Wait until every key in ``keys`` has a matching subscriber; False on timeout."""
        deadline = self.loop.time() + timeout
        pending = list(keys)
        while pending:
            pending = [k for k in pending if not self.has_subscribers(k)]
            if not pending:
                break
            if self.loop.time() >= deadline:
                return False
            await asyncio.sleep(poll)
        return True

    def declare_alive(self, key: str) -> Any:
        """Hold a liveliness token on ``key`` until :meth:`close` (or the process dies)."""
        self._check_process()
        token = self.session.liveliness().declare_token(key)
        self._tokens.append(token)
        return token

    # ---- shutdown ---------------------------------------------------------------------------
    def close(self) -> None:
        for inbox in self._inboxes:
            inbox.close()
        for obj in list(self._publishers.values()) + self._tokens:
            try:
                obj.undeclare()
            except Exception as exc:  # session already closed
                log.debug("undeclaring: %s", exc)
        self._inboxes.clear()
        self._publishers.clear()
        self._tokens.clear()

    def __enter__(self) -> Bridge:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
