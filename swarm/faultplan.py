"""Fault scenario files: a timeline of radio and process faults, read from TOML.

A file is a list of ``[[event]]`` tables (and an optional top-level ``description``)::

    [[event]]
    tick = 100                      # required: the tick it lands on (0 <= tick < max steps)
    loss = 0.3                      # team-wide loss probability
    noise = 0.01                    # Gaussian sigma on latent payloads
    latency = 5                     # extra latency (ticks)
    bandwidth = 20000               # bytes/s per transmitter, or "off"
    channel = 50000                 # bytes/s a receiver takes in (shared by its range), or "off"
    partition = [[0, 1], [2, 3, 4]] # replaces the partition ([] removes it)
    down = ["0:3"]                  # replaces the set of directed links that are down ([]: none)
    clear = true                    # first back to the configured radio, then the keys above

    [[event]]                       # process events: the distributed runtime only
    tick = 150
    kill = "agent:2"                # or "radio" or "sim"
    restart_after = 30              # started again 30 ticks later (agents with --resume)

    [[event]]
    tick = 200
    pause = "agent:1"               # SIGSTOP ...
    resume_after = 20               # ... SIGCONT 20 ticks later

When a radio event lands: the radio faults of tick K are set just before the radio schedules the
messages sent at tick K (in both runtimes, so the same seed and file give the same metrics bit
for bit).  Several events on one tick apply in file order, then the radio is set once.  The
keys an event does not name keep their value.  Process events land when the sim reports tick K
to the launcher (its progress messages), which is not on a tick boundary of the processes.

Every mistake (not TOML, an unknown key, a value out of range, a robot id or tick outside the
scenario, a process event in the embedded runtime) is one :class:`FaultPlanError` line naming
the file and the event.  :func:`timeline_record` is the record of an application, the same in
both runtimes (``RUN_DIR/faults_timeline.jsonl`` and ``metrics["faults_timeline"]``).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from sim.radio import LinkFaults

from .errors import UsageError

__all__ = ["FaultEvent", "FaultPlan", "FaultPlanError", "load_fault_plan", "parse_fault_plan", "apply_events",
           "timeline_record", "embedded_timeline", "write_timeline", "RADIO_KEYS", "PROCESS_KEYS", "PROCESS_TARGETS"]

RADIO_KEYS = ("loss", "noise", "latency", "bandwidth", "channel", "partition", "down", "clear")
PROCESS_KEYS = ("kill", "pause", "resume_after", "restart_after")
PROCESS_TARGETS = ('"agent:K"', '"radio"', '"sim"')


class FaultPlanError(UsageError, ValueError):
    """A fault scenario file (or its JSON form) that cannot be run; one line."""


@dataclass(frozen=True)
class FaultEvent:
    """One ``[[event]]`` of a fault file (``None``: not given).  ``bandwidth``/``channel`` in
    bytes/s, ``inf`` for ``"off"``; ``down``: directed links ``(a, b)``; ``kill``/``pause``: a
    process name of the run (``agent-K``, ``radio``, ``sim``); ``index``: 1-based position in the file."""

    tick: int
    index: int = 0
    loss: float | None = None
    noise: float | None = None
    latency: int | None = None
    bandwidth: float | None = None
    channel: float | None = None
    partition: tuple[tuple[int, ...], ...] | None = None
    down: tuple[tuple[int, int], ...] | None = None
    clear: bool = False
    kill: str | None = None
    pause: str | None = None
    resume_after: int | None = None
    restart_after: int | None = None

    @property
    def is_radio(self) -> bool:
        return self.clear or any(getattr(self, k) is not None for k in RADIO_KEYS if k != "clear")

    @property
    def is_process(self) -> bool:
        return self.kill is not None or self.pause is not None

    def to_json(self) -> dict[str, Any]:
        """The event as its file gave it (TOML key names, ``"off"``, ``"a:b"``, ``"agent:K"``)."""
        out: dict[str, Any] = {"tick": self.tick}
        for k in ("loss", "noise", "latency", "resume_after", "restart_after"):
            if getattr(self, k) is not None:
                out[k] = getattr(self, k)
        for k in ("bandwidth", "channel"):
            v = getattr(self, k)
            if v is not None:
                out[k] = "off" if math.isinf(v) else v
        if self.partition is not None:
            out["partition"] = [list(g) for g in self.partition]
        if self.down is not None:
            out["down"] = [f"{a}:{b}" for a, b in self.down]
        if self.clear:
            out["clear"] = True
        for k in ("kill", "pause"):
            v = getattr(self, k)
            if v is not None:
                out[k] = v.replace("-", ":")
        return out


def apply_events(current: LinkFaults, events: list[FaultEvent] | tuple[FaultEvent, ...]) -> LinkFaults:
    """The radio faults after the radio ``events`` (in order) on top of ``current``."""
    f = current
    for ev in events:
        if not ev.is_radio:
            continue
        if ev.clear:
            f = LinkFaults()
        changes: dict[str, Any] = {}
        for key, name in (("loss", "loss"), ("noise", "noise_sigma"), ("latency", "latency_ticks"),
                          ("bandwidth", "bandwidth"), ("channel", "channel")):
            if getattr(ev, key) is not None:
                changes[name] = getattr(ev, key)
        if ev.partition is not None:
            changes["partition"] = tuple(frozenset(g) for g in ev.partition)
        if ev.down is not None:
            changes["down"] = frozenset(ev.down)
        f = replace(f, **changes)
    return f


@dataclass(frozen=True)
class FaultPlan:
    """The events of a fault file, sorted by tick (file order within a tick); ``source``: the
    file they came from (for messages)."""

    events: tuple[FaultEvent, ...]
    source: str = "faults"
    by_tick: dict[int, tuple[FaultEvent, ...]] = field(default_factory=dict, init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        ordered = tuple(sorted(self.events, key=lambda e: (e.tick, e.index)))
        object.__setattr__(self, "events", ordered)
        groups: dict[int, list[FaultEvent]] = {}
        for ev in ordered:
            if ev.is_radio:
                groups.setdefault(ev.tick, []).append(ev)
        object.__setattr__(self, "by_tick", {t: tuple(v) for t, v in groups.items()})

    @property
    def radio_events(self) -> tuple[FaultEvent, ...]:
        return tuple(e for e in self.events if e.is_radio)

    @property
    def process_events(self) -> tuple[FaultEvent, ...]:
        return tuple(e for e in self.events if e.is_process)

    def radio_schedule(self) -> dict[int, LinkFaults]:
        """tick -> the radio faults from that tick on (from the configured radio at tick 0):
        what :class:`agents.team.EmbeddedTeam` takes as ``fault_schedule``."""
        out: dict[int, LinkFaults] = {}
        f = LinkFaults()
        for t in sorted(self.by_tick):
            f = apply_events(f, self.by_tick[t])
            out[t] = f
        return out

    def radio_between(self, after: int, upto: int) -> list[tuple[int, tuple[FaultEvent, ...]]]:
        """The radio events with ``after < tick <= upto``, per tick ascending (a radio that
        schedules every tick gets exactly the events of ``upto``)."""
        return [(t, self.by_tick[t]) for t in sorted(self.by_tick) if after < t <= upto]

    def check(self, n_agents: int, max_steps: int, runtime: str | None = None) -> None:
        """:class:`FaultPlanError` when an event names a robot >= ``n_agents``, a tick >=
        ``max_steps``, or (``runtime="embedded"``) a process."""
        for ev in self.events:
            where = f"{self.source}: event {ev.index} (tick {ev.tick})"
            if ev.tick >= max_steps:
                raise FaultPlanError(f"{where}: tick {ev.tick} is past the run's last tick {max_steps - 1}")
            ids = [r for g in ev.partition or () for r in g] + [r for link in ev.down or () for r in link]
            ids += [int(p.split("-")[1]) for p in (ev.kill, ev.pause) if p is not None and p.startswith("agent-")]
            bad = sorted({r for r in ids if r >= n_agents})
            if bad:
                raise FaultPlanError(f"{where}: robot {bad[0]} is not in a team of {n_agents} (ids 0..{n_agents - 1})")
            if runtime == "embedded" and ev.is_process:
                key = "kill" if ev.kill is not None else "pause"
                raise FaultPlanError(f"{where}: {key} is a process event and the embedded runtime has no processes "
                                     f"(use --runtime distributed)")

    def to_json(self) -> dict[str, Any]:
        """The file's events in the file's order (so that event numbers survive the round trip)."""
        return {"source": self.source, "events": [e.to_json() for e in sorted(self.events, key=lambda e: e.index)]}

    @classmethod
    def from_json(cls, d: Any) -> FaultPlan:
        """Inverse of :meth:`to_json` (validated like a file)."""
        if not isinstance(d, dict) or not isinstance(d.get("events"), list):
            raise FaultPlanError(f"a fault plan is an object with a list of events, got {d!r:.80}")
        return parse_fault_plan({"event": d["events"]}, str(d.get("source", "faults")))


# ----------------------------------------------------------------------------------------------
# parsing

def load_fault_plan(path: str | Path, n_agents: int | None = None, max_steps: int | None = None,
                    runtime: str | None = None) -> FaultPlan:
    """Read and validate the fault file ``path`` (checked against the team and the tick limit
    when given); :class:`FaultPlanError` (one line) otherwise."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise FaultPlanError(f"{p}: cannot read the fault file ({exc.strerror or exc})") from None
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise FaultPlanError(f"{p}: not a TOML fault file (not UTF-8 text)") from None
    except tomllib.TOMLDecodeError as exc:
        raise FaultPlanError(f"{p}: not a TOML fault file ({' '.join(str(exc).split())})") from None
    plan = parse_fault_plan(doc, str(p))
    if n_agents is not None and max_steps is not None:
        plan.check(n_agents, max_steps, runtime)
    return plan


def parse_fault_plan(doc: dict[str, Any], source: str = "faults") -> FaultPlan:
    """The plan of a parsed TOML document ``{"event": [...]}``."""
    unknown = sorted(set(doc) - {"event", "description"})
    if unknown:
        raise FaultPlanError(f"{source}: unknown top-level key {unknown[0]!r} (a fault file holds [[event]] tables "
                             f"and an optional description)")
    if "description" in doc and not isinstance(doc["description"], str):
        raise FaultPlanError(f"{source}: description must be a string")
    events = doc.get("event")
    if not isinstance(events, list) or not events:
        raise FaultPlanError(f"{source}: no [[event]] tables")
    return FaultPlan(tuple(_event(e, i + 1, source) for i, e in enumerate(events)), source)


def _event(e: Any, index: int, source: str) -> FaultEvent:
    if not isinstance(e, dict):
        raise FaultPlanError(f"{source}: event {index} is not a table")
    where = f"{source}: event {index}"
    if "tick" not in e:
        raise FaultPlanError(f"{where}: no tick")
    tick = _int(e["tick"], f"{where}: tick", 0)
    where = f"{where} (tick {tick})"
    unknown = sorted(set(e) - {"tick", *RADIO_KEYS, *PROCESS_KEYS})
    if unknown:
        raise FaultPlanError(f"{where}: unknown key {unknown[0]!r} (known: tick, {', '.join(RADIO_KEYS + PROCESS_KEYS)})")
    kw: dict[str, Any] = {}
    if "loss" in e:
        kw["loss"] = _number(e["loss"], f"{where}: loss", 0.0, 1.0)
    if "noise" in e:
        kw["noise"] = _number(e["noise"], f"{where}: noise", 0.0, math.inf)
    if "latency" in e:
        kw["latency"] = _int(e["latency"], f"{where}: latency", 0)
    for key in ("bandwidth", "channel"):
        if key in e:
            v = e[key]
            if v == "off":
                kw[key] = math.inf
            else:
                kw[key] = _number(v, f"{where}: {key} (bytes/s, or \"off\")", 0.0, math.inf, open_low=True)
    if "partition" in e:
        kw["partition"] = _partition(e["partition"], f"{where}: partition")
    if "down" in e:
        kw["down"] = _links(e["down"], f"{where}: down")
    if "clear" in e:
        if e["clear"] is not True:
            raise FaultPlanError(f"{where}: clear must be true (leave it out otherwise), got {e['clear']!r}")
        kw["clear"] = True
    if "kill" in e and "pause" in e:
        raise FaultPlanError(f"{where}: kill and pause in one event; use two events")
    if "kill" in e:
        kw["kill"] = _target(e["kill"], f"{where}: kill")
    if "pause" in e:
        kw["pause"] = _target(e["pause"], f"{where}: pause")
        if not kw["pause"].startswith("agent-"):
            raise FaultPlanError(f"{where}: pause takes \"agent:K\" (a paused {kw['pause']} would stop the clock "
                                 f"that resume_after counts), got {e['pause']!r}")
    if "resume_after" in e:
        if "pause" not in e:
            raise FaultPlanError(f"{where}: resume_after belongs to a pause event")
        kw["resume_after"] = _int(e["resume_after"], f"{where}: resume_after", 1)
    if "restart_after" in e:
        if "kill" not in e:
            raise FaultPlanError(f"{where}: restart_after belongs to a kill event")
        kw["restart_after"] = _int(e["restart_after"], f"{where}: restart_after", 0)
        if kw["kill"] == "sim" and kw["restart_after"] != 0:
            raise FaultPlanError(f"{where}: restart_after for the sim must be 0 (no tick passes while the world is "
                                 f"down: it restarts at once from its checkpoint)")
    ev = FaultEvent(tick=tick, index=index, **kw)
    if not (ev.is_radio or ev.is_process):
        raise FaultPlanError(f"{where}: the event changes nothing (give one of {', '.join(RADIO_KEYS + ('kill', 'pause'))})")
    if ev.is_radio and ev.is_process:
        raise FaultPlanError(f"{where}: radio and process faults in one event; use two events")
    return ev


def _int(v: Any, what: str, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise FaultPlanError(f"{what} must be an integer >= {lo}, got {v!r}")
    if v < lo:
        raise FaultPlanError(f"{what} must be >= {lo}, got {v}")
    return int(v)


def _number(v: Any, what: str, lo: float, hi: float, open_low: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise FaultPlanError(f"{what} must be a number, got {v!r}")
    x = float(v)
    if not math.isfinite(x) or x < lo or x > hi or (open_low and x <= lo):
        rng = f"> {lo:g}" if open_low else (f">= {lo:g}" if math.isinf(hi) else f"in [{lo:g}, {hi:g}]")
        raise FaultPlanError(f"{what} must be finite and {rng}, got {v!r}")
    return x


def _robot(v: Any, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise FaultPlanError(f"{what}: robot ids are integers >= 0, got {v!r}")
    return int(v)


def _partition(v: Any, what: str) -> tuple[tuple[int, ...], ...]:
    if not isinstance(v, list) or not all(isinstance(g, list) for g in v):
        raise FaultPlanError(f"{what} must be a list of groups of robot ids, like [[0, 1], [2, 3]], got {v!r}")
    groups = tuple(tuple(_robot(r, what) for r in g) for g in v)
    seen: set[int] = set()
    for g in groups:
        if not g:
            raise FaultPlanError(f"{what}: an empty group")
        if seen.intersection(g) or len(set(g)) != len(g):
            raise FaultPlanError(f"{what}: a robot is in two groups")
        seen.update(g)
    return groups


def _links(v: Any, what: str) -> tuple[tuple[int, int], ...]:
    if not isinstance(v, list):
        raise FaultPlanError(f"{what} must be a list of directed links like [\"0:3\"], got {v!r}")
    out = []
    for item in v:
        parts = item.split(":") if isinstance(item, str) else []
        if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
            raise FaultPlanError(f"{what}: {item!r} is not a directed link A:B of robot ids")
        a, b = int(parts[0]), int(parts[1])
        if a == b:
            raise FaultPlanError(f"{what}: link {item!r} joins a robot to itself")
        out.append((a, b))
    return tuple(sorted(set(out)))


def _target(v: Any, what: str) -> str:
    """``"agent:K"`` -> ``"agent-K"`` (the run's process name), ``"radio"``, ``"sim"``."""
    if v in ("radio", "sim"):
        return str(v)
    if isinstance(v, str) and v.startswith("agent:") and v[6:].isdigit():
        return f"agent-{int(v[6:])}"
    raise FaultPlanError(f"{what} must be one of {', '.join(PROCESS_TARGETS)}, got {v!r}")


def timeline_record(tick: int, events: tuple[FaultEvent, ...] | list[FaultEvent], faults: LinkFaults,
                    counts_before: dict[str, int]) -> dict[str, Any]:
    """What both runtimes record when radio events land: the tick, the events (as in the
    file), the radio faults in force afterwards and the radio counters just before."""
    from .nodes.radio_core import faults_state

    return {"tick": int(tick), "kind": "radio", "events": [e.index for e in events],
            "applied": [e.to_json() for e in events], "faults": faults_state(faults),
            "counts_before": {k: int(v) for k, v in counts_before.items()}}


def embedded_timeline(plan: FaultPlan, team: Any) -> list[dict[str, Any]]:
    """The timeline an :class:`agents.team.EmbeddedTeam` run with ``plan.radio_schedule()``
    applied (its ``faults_applied``), as :func:`timeline_record` s."""
    schedule = plan.radio_schedule()
    return [timeline_record(t, plan.by_tick[t], schedule[t], counts) for t, counts in team.faults_applied]


def write_timeline(path: str | Path, records: list[dict[str, Any]]) -> None:
    """``records`` as JSON lines (``RUN_DIR/faults_timeline.jsonl``), by tick."""
    import json

    lines = [json.dumps(r, default=str) for r in sorted(records, key=lambda r: (r.get("tick", 0), r.get("kind", "")))]
    Path(path).write_text("".join(line + "\n" for line in lines))
