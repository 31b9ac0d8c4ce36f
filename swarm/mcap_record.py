"""A run as an MCAP file that robotics tools open (``swarm run --mcap FILE``): Foxglove, the
``mcap`` CLI, any MCAP reader.

:class:`McapLog` writes the channels (JSON messages, JSON schemas of :mod:`swarm.mcap_schemas`;
``docs/recordings.md`` lists them); :class:`EmbeddedRecorder` feeds it from the embedded team
tick by tick; :mod:`swarm.mcap_merge` feeds it from a distributed run's node files.  Both
runtimes write the same messages in the same order for the same scenario.

Time: a message about tick k has ``log_time = publish_time = k * dt`` in ns (simulated time,
``dt`` from the preset); no wall clock reaches the file, so two runs of one scenario give the
same messages.  Positions are in px of the map (x along columns, y along rows, frame ``world``):
the Foxglove 3D panel shows them over the grids, whose cells are 1 px (or the downsampling
factor) on a side.
"""

from __future__ import annotations

import base64
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from agents import bitmaps
from sim.radio import LinkFaults

from .errors import UsageError
from .mcap_schemas import FREE, LOG_INFO, NUMERIC_UINT8, OCCUPIED, UNKNOWN, schema_bytes

__all__ = ["McapLog", "EmbeddedRecorder", "MAP_EVERY", "MAX_GRID_SIDE", "check_mcap_path", "occupancy",
           "robot_topics", "GLOBAL_TOPICS", "faults_timeline_events", "run_metadata"]

MAP_EVERY = 10
"""Default ticks between two map recordings of a robot (1 s of simulated time at dt 0.1 s)."""
MAX_GRID_SIDE = 256
"""Grids are downsampled by the smallest integer factor that brings the map's longer side to at
most this many cells (the small preset's 256 px maps are recorded as they are, the paper's
512 px ones at 2 px per cell)."""
FRAME = "world"
GLOBAL_TOPICS = ("/world/map", "/coverage", "/radio/stats", "/faults")
_ROBOT_CHANNELS = (("pose", "foxglove.PoseInFrame"), ("velocity", "foxglove.Vector3"),
                   ("waypoint", "foxglove.PoseInFrame"), ("fused_map", "foxglove.Grid"), ("self_map", "foxglove.Grid"))
_GLOBAL_SCHEMAS = {"/world/map": "foxglove.Grid", "/coverage": "swarm.Coverage", "/radio/stats": "swarm.RadioStats",
                   "/faults": "foxglove.Log"}


def robot_topics(robot: int) -> list[str]:
    """The topics of robot ``robot``: ``/robot/K/{pose,velocity,waypoint,fused_map,self_map}``."""
    return [f"/robot/{int(robot)}/{name}" for name, _ in _ROBOT_CHANNELS]


def check_mcap_path(path: str | Path) -> Path:
    """``--mcap FILE`` checked before the run starts (UsageError, one line)."""
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"--mcap {p} is a directory; give a file name (e.g. run.mcap)")
    if not p.parent.is_dir():
        raise UsageError(f"--mcap {p}: directory {p.parent} does not exist")
    return p


def occupancy(obstacles: np.ndarray, explored: np.ndarray, factor: int = 1) -> np.ndarray:
    """(H', W') uint8 grid of (H, W) bool maps: :data:`UNKNOWN` where nothing is explored,
    :data:`OCCUPIED` where an explored cell is an obstacle, else :data:`FREE`.  ``factor`` > 1:
    blocks of factor x factor cells (the map padded with unknown cells), occupied when one of
    its explored cells is, free when one is explored, unknown otherwise."""
    obs = np.asarray(obstacles, bool) & np.asarray(explored, bool)
    exp = np.asarray(explored, bool)
    if factor > 1:
        h, w = exp.shape
        hp, wp = -(-h // factor) * factor, -(-w // factor) * factor

        def blocks(a: np.ndarray) -> np.ndarray:
            pad = np.zeros((hp, wp), bool)
            pad[:h, :w] = a
            out = np.zeros((hp // factor, wp // factor), bool)
            for i in range(factor):  # strided ORs: ~20x faster than reshape(...).any(axis=(1, 3))
                for j in range(factor):
                    out |= pad[i::factor, j::factor]
            return out

        obs, exp = blocks(obs), blocks(exp)
    out = np.full(exp.shape, UNKNOWN, np.uint8)
    out[exp] = FREE
    out[obs] = OCCUPIED
    return out


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose(ns: int, x: float, y: float, yaw: float | None) -> dict[str, Any]:
    qz, qw = (0.0, 1.0) if yaw is None else (math.sin(yaw / 2), math.cos(yaw / 2))
    return {"timestamp": _stamp(ns), "frame_id": FRAME,
            "pose": {"position": {"x": x, "y": y, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": qz, "w": qw}}}


class McapLog:
    """One run's MCAP file at ``path``: ``n`` robots, ticks of ``dt`` s, maps of ``shape``
    (H, W) downsampled to at most :data:`MAX_GRID_SIDE` cells a side.  Call the methods in
    tick order (the file is also indexed, so readers may ask for any order); :meth:`close`
    finishes it."""

    def __init__(self, path: Path, n: int, dt: float, shape: tuple[int, int], metadata: dict[str, str] | None = None):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.n = int(n)
        self.dt_ns = int(round(float(dt) * 1e9))
        self.shape = (int(shape[0]), int(shape[1]))
        self.factor = max(1, -(-max(self.shape) // MAX_GRID_SIDE))
        self.fh = open(self.path, "wb")
        self.writer = Writer(self.fh, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library="swarm-explore")
        schema_ids: dict[str, int] = {}

        def channel(topic: str, schema: str) -> int:
            if schema not in schema_ids:
                schema_ids[schema] = self.writer.register_schema(schema, "jsonschema", schema_bytes(schema))
            return self.writer.register_channel(topic, "json", schema_ids[schema])

        self.channels = {t: channel(t, s) for t, s in _GLOBAL_SCHEMAS.items()}
        for r in range(self.n):
            for (_, schema), topic in zip(_ROBOT_CHANNELS, robot_topics(r)):
                self.channels[topic] = channel(topic, schema)
        self.counts: dict[str, int] = {t: 0 for t in self.channels}
        self._radio_before: dict[str, int] = {}
        if metadata:
            self.writer.add_metadata("swarm.run", {str(k): str(v) for k, v in metadata.items()})

    def _put(self, topic: str, tick: int, msg: dict[str, Any]) -> None:
        ns = int(tick) * self.dt_ns
        data = json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
        self.writer.add_message(self.channels[topic], log_time=ns, publish_time=ns, data=data,
                                sequence=self.counts[topic])
        self.counts[topic] += 1

    def ns(self, tick: int) -> int:
        return int(tick) * self.dt_ns

    # -- per tick ---------------------------------------------------------------------------
    def robot_state(self, tick: int, robot: int, pos: np.ndarray, vel: np.ndarray) -> None:
        """Robot ``robot`` at the start of ``tick``: ``pos`` (2,) px, ``vel`` (2,) px/s; the
        pose's heading is the direction of motion (none when at rest)."""
        ns, r = self.ns(tick), int(robot)
        x, y = float(pos[0]), float(pos[1])
        vx, vy = float(vel[0]), float(vel[1])
        yaw = math.atan2(vy, vx) if (vx or vy) else None
        self._put(f"/robot/{r}/pose", tick, _pose(ns, x, y, yaw))
        self._put(f"/robot/{r}/velocity", tick, {"x": vx, "y": vy, "z": 0.0})

    def waypoint(self, tick: int, robot: int, target: np.ndarray) -> None:
        """The target (2,) px robot ``robot`` decided on at ``tick`` (none when not finite)."""
        if not np.isfinite(target).all():
            return
        self._put(f"/robot/{int(robot)}/waypoint", tick, _pose(self.ns(tick), float(target[0]), float(target[1]), None))

    def coverage(self, tick: int, value: float) -> None:
        self._put("/coverage", tick, {"timestamp": _stamp(self.ns(tick)), "tick": int(tick), "coverage": float(value)})

    def radio(self, tick: int, totals: dict[str, int]) -> None:
        """The radio's counters (run totals) after scheduling the messages of ``tick``; the
        message holds their increase over the previous call and the totals."""
        now = {str(k): int(v) for k, v in sorted(totals.items())}
        msg: dict[str, Any] = {"timestamp": _stamp(self.ns(tick)), "tick": int(tick)}
        msg.update({k: v - self._radio_before.get(k, 0) for k, v in now.items()})
        msg["total"] = now
        self._radio_before = now
        self._put("/radio/stats", tick, msg)

    def grid(self, topic: str, tick: int, obstacles: np.ndarray, explored: np.ndarray) -> None:
        """(H, W) bool maps as a ``foxglove.Grid`` of one UINT8 ``occupancy`` field."""
        cells = occupancy(obstacles, explored, self.factor)
        f = float(self.factor)
        self._put(topic, tick, {
            "timestamp": _stamp(self.ns(tick)), "frame_id": FRAME,
            "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            "column_count": int(cells.shape[1]), "cell_size": {"x": f, "y": f}, "row_stride": int(cells.shape[1]),
            "cell_stride": 1, "fields": [{"name": "occupancy", "offset": 0, "type": NUMERIC_UINT8}],
            "data": base64.b64encode(cells.tobytes()).decode("ascii")})

    def maps(self, tick: int, robot: int, planes: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]) -> None:
        """Robot ``robot``'s maps after ``tick``: packed (H, words) uint64 ``(fused_obs,
        fused_exp, self_obs, self_exp)`` as :class:`agents.mind.Minds` holds them."""
        w = self.shape[1]
        fo, fe, so, se = (bitmaps.unpack(p, w) for p in planes)
        self.grid(f"/robot/{int(robot)}/fused_map", tick, fo, fe)
        self.grid(f"/robot/{int(robot)}/self_map", tick, so, se)

    def fault(self, tick: int, event: dict[str, Any], source: str) -> None:
        """One fault event in force from ``tick`` (a ``foxglove.Log`` line of compact JSON)."""
        self._put("/faults", tick, {"timestamp": _stamp(self.ns(tick)), "level": LOG_INFO,
                                    "message": json.dumps(event, separators=(",", ":"), sort_keys=True, default=str),
                                    "name": source, "file": "", "line": 0})

    def close(self) -> dict[str, int]:
        """Finish the file; returns the message count per topic."""
        self.writer.finish()
        self.fh.close()
        return dict(self.counts)


def faults_timeline_events(run_dir: Path) -> list[dict] | None:
    """The fault timeline a run directory holds (``faults_timeline.json``: a list of events,
    or ``{"events": [...]}``; ``faults_timeline.jsonl``: one event a line), each with its
    ``tick``; None when the run has none."""
    run_dir = Path(run_dir)
    for name in ("faults_timeline.json", "faults_timeline.jsonl"):
        path = run_dir / name
        if not path.is_file():
            continue
        text = path.read_text()
        if name.endswith(".jsonl"):
            events = [json.loads(line) for line in text.splitlines() if line.strip()]
        else:
            doc = json.loads(text)
            events = doc.get("events", []) if isinstance(doc, dict) else doc
        return [e for e in events if isinstance(e, dict) and isinstance(e.get("tick"), int)]
    return None


class EmbeddedRecorder:
    """The embedded runtime's MCAP recording: :meth:`on_tick` is called with the team before
    its first tick and after every tick (:func:`swarm.episode.run_embedded`'s ``on_tick``),
    :meth:`close` after the run's outputs are written.

    Per tick k: each robot's pose and velocity at the start of k, its waypoint decided at k,
    the coverage and the radio counters after k; every ``map_every`` ticks (and after the last
    tick) each robot's fused and self maps after k.  Faults set on the team's radio between
    two ticks (or before the first) are a fault event of the next tick, the first one whose
    messages they act on, as the radio node logs them."""

    def __init__(self, path: Path, sc, map_every: int = MAP_EVERY) -> None:
        self.path, self.sc, self.map_every = Path(path), sc, max(1, int(map_every))
        self.log: McapLog | None = None
        self.prev: tuple[np.ndarray, np.ndarray] | None = None
        self.faults = LinkFaults()  # what a radio starts with: faults set before tick 0 are an event of tick 0
        self.fault_events: list[tuple[int, dict]] = []
        self.last_maps = -1
        self.team = None  # the team of the last on_tick (close() writes its final maps)

    def on_tick(self, team) -> None:
        if self.log is None:
            self.log = McapLog(self.path, team.n_agents, self.sc.preset.world.dt, team.grid.shape,
                               metadata=run_metadata(self.sc))
            self.log.grid("/world/map", 0, team.grid, np.ones_like(team.grid, bool))
        if team.tick > 0 and self.prev is not None:
            k = team.tick - 1
            log = self.log
            pos, vel = self.prev
            for r in range(team.n_agents):
                log.robot_state(k, r, pos[r], vel[r])
                log.waypoint(k, r, team.targets[r])
            log.coverage(k, team.coverage)
            log.radio(k, team.radio.totals())
            if k % self.map_every == 0:
                self._maps(team, k)
        if team.radio.faults != self.faults:
            from .nodes.radio_core import faults_state

            self.faults = team.radio.faults
            self.fault_events.append((team.tick, {"faults": faults_state(team.radio.faults)}))
        self.prev = (team.state.pos.copy(), team.state.vel.copy())
        self.team = team

    def _maps(self, team, k: int) -> None:
        assert self.log is not None
        m = team.minds
        for r in range(team.n_agents):
            self.log.maps(k, r, (m.fused_obs[r], m.fused_exp[r], m.self_obs[r], m.self_exp[r]))
        self.last_maps = k

    def close(self, run_dir: Path | None = None) -> dict[str, int]:
        """Finish the file (the maps after the last tick, the fault events: the run's
        ``faults_timeline`` when ``run_dir`` holds one, else the changes seen); returns the
        message count per topic."""
        if self.log is None:
            raise RuntimeError("close() before the first on_tick()")
        team = self.team
        if team is not None and team.tick > 0 and self.last_maps != team.tick - 1:
            self._maps(team, team.tick - 1)
        timeline = faults_timeline_events(run_dir) if run_dir is not None else None
        events = [(int(e["tick"]), e) for e in timeline] if timeline is not None else self.fault_events
        for tick, event in events:
            self.log.fault(tick, event, "timeline" if timeline is not None else "radio")
        return self.log.close()


def run_metadata(sc) -> dict[str, str]:
    """The file's ``swarm.run`` metadata record: the scenario (JSON); nothing of the runtime,
    so that both runtimes' files hold the same."""
    return {"scenario": json.dumps(sc.to_dict(), sort_keys=True, default=str)}
