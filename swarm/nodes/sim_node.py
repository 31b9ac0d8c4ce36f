"""``swarm sim``: the world and the clock of the distributed runtime (the zenoh hub).

:class:`SimWorld` is the world part of :meth:`agents.team.EmbeddedTeam.step`, without minds:
the same spawn stream, sensing, float32-rounded setpoints, kinematics and coverage (the union
of what every robot sensed, kept per robot as packed self exploration maps exactly as
:meth:`agents.mind.Minds.sense` keeps them), so a lockstep run reproduces the embedded one.

The node (:func:`run_sim`), per tick k (``docs/distributed.md``):

1. senses for every robot, publishes ``ctl/world`` (true positions of k, live robots), then per
   live robot its ``robot/<id>/sensor`` frame (exact float64 state) and ``mavlink/down``
   (LOCAL_POSITION_NED every tick, HEARTBEAT every 10 ticks, signed with the robot's key);
2. lockstep: waits for every live robot's signed setpoint of tick k until the deadline; a
   missing one is a failsafe (zero acceleration), counted per robot.  Real time: waits until
   ``dt`` of wall time has passed and uses each robot's latest setpoint (a failsafe when it is
   older than ``STALE_TICKS``);
3. integrates; a robot whose liveliness token vanished is *lost*: stopped (zero velocity, zero
   acceleration) for the rest of the run, counted and reported; it rejoins if its token returns;
4. publishes ``ctl/progress``; stops at the preset's stop coverage or after ``max_steps``.

At the end it publishes ``ctl/run`` stop (tick = ticks done) until the radio and the agents
are gone, and writes ``nodes/sim.npz`` (trajectory per tick, coverage curve, collisions, frames)
and ``nodes/sim.json`` (summary, counters, lost robots, failsafes, rejects).

Restarts (``docs/distributed.md`` "Radio and sim restarts"): every ``--checkpoint-every T``
ticks (default 10, 0: never) the sim writes ``nodes/sim.ckpt`` atomically (tick, robot states and
counters, self exploration maps, coverage, its own counters and events, a fingerprint of the
run) after appending the per-tick record since the previous checkpoint to ``nodes/sim.journal``
(so a checkpoint costs what the state costs, not what the history costs).  The world draws no
random numbers after the spawn (kinematics and sensing are deterministic), so no generator state
is needed: a world restored from a checkpoint and given the same setpoints continues bit for bit
(``tests/swarm/faults/test_restart_services.py``).  ``swarm sim ... --resume`` restores it and goes
on from its tick (a clear one-line error, exit code 2, for a missing, damaged or foreign file).
While the radio is gone the sim goes on (it never waits for the radio), counting
``ticks_without_radio``; when the radio's token comes back it publishes the current world again.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import time
import zipfile
from pathlib import Path
from typing import Any, Optional

import msgpack

import numpy as np

from agents import bitmaps
from agents.team import run_seeds
from sim import kinematics, sensing

from ..keys import KeyExprError
from ..keystore import KeyStore, KeyStoreError
from ..mavlink import MavlinkEncoder, MavlinkParser, Setpoint
from ..scenario import Scenario, build_grid
from ..transport import AliveEvent, Received
from ..wire import (
    Progress, RejectCounter, RunCommand, decode_control, decode_ready, encode_control, encode_progress,
    encode_sensor, encode_world,
)
from .common import thread_cpu, STOP, NodeOptions, NodeShell, json_default, load_scenario, results_dir, write_json

__all__ = ["SimWorld", "run_sim", "STALE_TICKS", "HEARTBEAT_EVERY", "CheckpointError", "Checkpointer",
           "load_checkpoint", "CHECKPOINT_FILE", "JOURNAL_FILE", "DEFAULT_CHECKPOINT_EVERY", "RESUME_WAIT_S"]

STALE_TICKS = 10
"""Real-time mode: a setpoint older than this many ticks is not used (failsafe)."""
HEARTBEAT_EVERY = 10
"""Ticks between MAVLink heartbeats (1 Hz at dt = 0.1 s)."""
CHECKPOINT_FILE = "sim.ckpt"
"""``RUN_DIR/nodes/`` file: the latest sim checkpoint (npz, written atomically)."""
JOURNAL_FILE = "sim.journal"
"""``RUN_DIR/nodes/`` file: the per-tick record, appended in chunks at each checkpoint (msgpack)."""
DEFAULT_CHECKPOINT_EVERY = 10
"""Ticks between sim checkpoints (1 s of simulated time at dt = 0.1 s)."""
RESUME_WAIT_S = 30.0
"""A resumed sim waits at most this long (s) for the robots live at its checkpoint and the radio."""
_ROW_FIELDS = ("accel", "moved", "obstacle_hit", "robot_hit", "rejected", "coverage", "live", "failsafe")
_STATE_FIELDS = ("pos", "vel", "distance", "obstacle_collisions", "robot_collisions", "rejected_commands")


class CheckpointError(ValueError):
    """A sim checkpoint that cannot be used (missing, damaged, another run's); one-line message."""


class SimWorld:
    """The world of one run, stepped tick by tick; pure (no I/O), deterministic.

    ``sense()`` then ``step(accel, live)`` per tick; the arrays of :meth:`arrays` hold the
    trajectory and what :class:`sim.metrics.EpisodeRecorder` needs to summarise the episode.
    """

    def __init__(self, sc: Scenario, grid: Optional[np.ndarray] = None, frame_every: int = 0) -> None:
        cfg = sc.preset
        self.sc = sc
        self.n = int(sc.n_agents)
        self.grid = np.asarray(build_grid(sc) if grid is None else grid, dtype=bool)
        self.forbidden = kinematics.forbidden_grid(self.grid, cfg.world.collision_radius)
        streams = run_seeds(sc.seed)
        pos = kinematics.spawn(self.n, self.grid, cfg.world, np.random.default_rng(streams["spawn"]),
                               forbidden=self.forbidden)
        self.state = kinematics.RobotState.at_rest(pos)
        self.spawn_state = self.state
        h, w = self.grid.shape
        self.self_exp = np.zeros((self.n, h, bitmaps.words_per_row(w)), dtype=np.uint64)
        self.tick = 0
        self.coverage = 0.0
        self.frame_every = int(frame_every)
        self._patches: Optional[tuple[np.ndarray, np.ndarray, np.ndarray]] = None
        self.rec: dict[str, list] = {name: [] for name in (
            "pos", "vel", "accel", "moved", "obstacle_hit", "robot_hit", "rejected", "coverage", "live", "failsafe")}
        self.frames: dict[str, list] = {"tick": [], "union": [], "pos": []}
        self.rec["pos"].append(self.state.pos.copy())
        self.rec["vel"].append(self.state.vel.copy())
        self.rec_from = 0
        """Ticks ``< rec_from`` were journalled and dropped from memory (:meth:`forget_before`):
        ``rec[name][j]`` is step ``rec_from + j`` (``pos``/``vel``: ``[0]`` is the state at
        ``rec_from``), so a long run's memory stays flat."""

    def sense(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sensor windows of every robot at the current tick; updates the self exploration
        maps and the coverage (what ``Minds.sense`` + ``EmbeddedTeam`` compute)."""
        cfg = self.sc.preset.world
        origin, sensed, obstacles = sensing.sense(self.grid, self.state.pos, cfg.sensing_radius, cfg.line_of_sight)
        h, w = self.grid.shape
        p = sensed.shape[-1]
        for i in range(self.n):
            r0, c0 = (int(v) for v in origin[i])
            ra, rb = max(r0, 0), min(r0 + p, h)
            ca, cb = max(c0, 0), min(c0 + p, w)
            if ra >= rb or ca >= cb:
                continue
            bitmaps.or_region(self.self_exp[i], ra, ca, sensed[i, ra - r0: rb - r0, ca - c0: cb - c0])
        union = np.bitwise_or.reduce(self.self_exp, axis=0)
        self.coverage = float(bitmaps.popcount(union)) / self.grid.size
        self._union = union
        self._patches = (origin, sensed, obstacles)
        return origin, sensed, obstacles

    def step(self, accel: np.ndarray, live: np.ndarray, failsafe: Optional[np.ndarray] = None) -> kinematics.StepResult:
        """Integrate one tick.  ``accel`` (N, 2) as received (float64 of float32); robots not
        ``live`` are stopped (zero velocity and acceleration)."""
        cfg = self.sc.preset.world
        live = np.asarray(live, dtype=bool)
        accel = np.asarray(accel, dtype=np.float64).reshape(self.n, 2).copy()
        accel[~live] = 0.0
        # what the embedded runtime does too: setpoints are float32 on the wire
        accel = accel.astype(np.float32).astype(np.float64)
        if (~live).any():
            self.state.vel[~live] = 0.0
        result = kinematics.step(self.state, accel, self.grid, cfg, self.forbidden)
        self.state = result.state
        r = self.rec
        r["accel"].append(accel)
        r["moved"].append(result.moved)
        r["obstacle_hit"].append(result.obstacle_hit)
        r["robot_hit"].append(result.robot_hit)
        r["rejected"].append(result.rejected)
        r["coverage"].append(self.coverage)
        r["live"].append(live.copy())
        r["failsafe"].append(np.zeros(self.n, bool) if failsafe is None else np.asarray(failsafe, bool).copy())
        r["pos"].append(self.state.pos.copy())
        r["vel"].append(self.state.vel.copy())
        if self.frame_every and self.tick % self.frame_every == 0:
            self.frames["tick"].append(self.tick)
            self.frames["union"].append(self._union.copy())
            self.frames["pos"].append(self.state.pos.copy())
        self.tick += 1
        return result

    # -- checkpoints ------------------------------------------------------------------------
    def fingerprint(self) -> str:
        """sha256 of the scenario and the grid: a checkpoint of another world is refused."""
        h = hashlib.sha256(json.dumps(self.sc.to_dict(), sort_keys=True, default=str).encode())
        h.update(np.packbits(self.grid).tobytes())
        return h.hexdigest()

    def rows(self, start: int, stop: int) -> dict[str, Any]:
        """The per-tick record of steps ``start <= k < stop`` (a journal chunk; msgpack-able)."""
        out: dict[str, Any] = {"t0": int(start), "t1": int(stop)}
        if start < self.rec_from:
            raise ValueError(f"ticks before {self.rec_from} are no longer in memory (asked from {start})")
        a, b = start - self.rec_from, stop - self.rec_from
        for name in _ROW_FIELDS:
            out[name] = _pack_rows(self.rec[name][a:b])
        for name in ("pos", "vel"):  # rec[name][0] is the state at rec_from: step k's result is row k + 1
            out[name] = _pack_rows(self.rec[name][a + 1: b + 1])
        keep = [i for i, t in enumerate(self.frames["tick"]) if start <= t < stop]
        out["frames"] = {"tick": [self.frames["tick"][i] for i in keep],
                         "union": _pack_rows([self.frames["union"][i] for i in keep]),
                         "pos": _pack_rows([self.frames["pos"][i] for i in keep])}
        return out

    def forget_before(self, tick: int) -> None:
        """Drop the per-tick record of steps ``< tick`` from memory (they are in the journal;
        :meth:`arrays` takes them back from its chunks)."""
        k = int(tick) - self.rec_from
        if k <= 0:
            return
        for name in _ROW_FIELDS + ("pos", "vel"):
            del self.rec[name][:k]
        keep = [i for i, t in enumerate(self.frames["tick"]) if t >= tick]
        self.frames = {name: [v[i] for i in keep] for name, v in self.frames.items()}
        self.rec_from = int(tick)

    def state_arrays(self) -> dict[str, np.ndarray]:
        """The state at the current tick (before it is sensed): what a checkpoint holds."""
        out = {f"state_{name}": np.asarray(getattr(self.state, name)).copy() for name in _STATE_FIELDS}
        out["self_exp"] = self.self_exp
        return out

    def restore(self, tick: int, coverage: float, arrays: dict[str, np.ndarray], chunks: list[dict]) -> None:
        """Back to ``tick`` (a fresh world of the same scenario): the state and maps of
        ``arrays`` and the per-tick record of ``chunks`` (consecutive, from tick 0)."""
        self.state = kinematics.RobotState(**{name: np.array(arrays[f"state_{name}"]) for name in _STATE_FIELDS})
        self.self_exp = np.array(arrays["self_exp"], dtype=np.uint64)
        if self.self_exp.shape != (self.n, self.grid.shape[0], bitmaps.words_per_row(self.grid.shape[1])):
            raise CheckpointError(f"checkpoint maps have shape {self.self_exp.shape}, this world needs another")
        rec = {name: [] for name in self.rec}
        spawn = self.spawn_state
        rec["pos"], rec["vel"] = [spawn.pos.copy()], [spawn.vel.copy()]
        frames: dict[str, list] = {"tick": [], "union": [], "pos": []}
        expect = 0
        for c in chunks:
            if int(c["t0"]) != expect:
                raise CheckpointError(f"journal chunk starts at tick {c['t0']}, expected {expect}")
            expect = int(c["t1"])
            for name in _ROW_FIELDS + ("pos", "vel"):
                rec[name].extend(_unpack_rows(c[name]))
            frames["tick"].extend(int(t) for t in c["frames"]["tick"])
            frames["union"].extend(_unpack_rows(c["frames"]["union"]))
            frames["pos"].extend(_unpack_rows(c["frames"]["pos"]))
        if expect != tick or len(rec["accel"]) != tick:
            raise CheckpointError(f"the journal holds ticks 0..{expect - 1}, the checkpoint is at tick {tick}")
        self.rec, self.frames, self.rec_from = rec, frames, 0
        self.tick, self.coverage = int(tick), float(coverage)
        self._patches = None

    def done(self) -> Optional[str]:
        ep = self.sc.preset.episode
        if self.coverage >= ep.stop_coverage and self.tick > 0:
            return "coverage"
        if self.tick >= ep.max_steps:
            return "max_steps"
        return None

    def arrays(self, earlier: list[dict] = ()) -> dict[str, np.ndarray]:
        """The whole episode's record as arrays; ``earlier``: the journal chunks of the ticks
        before :attr:`rec_from` (consecutive from tick 0; needed once memory was spilled)."""
        n, r = self.n, self.rec
        if self.rec_from:
            got = sum(int(c["t1"]) - int(c["t0"]) for c in earlier if int(c["t1"]) <= self.rec_from)
            if got != self.rec_from:
                raise ValueError(f"arrays() needs the journal of ticks 0..{self.rec_from - 1}, got {got} ticks")
            old = {name: [] for name in r}
            frames: dict[str, list] = {"tick": [], "union": [], "pos": []}
            old["pos"], old["vel"] = [self.spawn_state.pos.copy()], [self.spawn_state.vel.copy()]
            for c in earlier:
                if int(c["t1"]) > self.rec_from:
                    continue
                for name in _ROW_FIELDS + ("pos", "vel"):
                    old[name].extend(_unpack_rows(c[name]))
                frames["tick"].extend(int(t) for t in c["frames"]["tick"])
                frames["union"].extend(_unpack_rows(c["frames"]["union"]))
                frames["pos"].extend(_unpack_rows(c["frames"]["pos"]))
            # old pos/vel end with the state at rec_from, which is r[...][0]: drop the duplicate
            r = {name: old[name] + (r[name][1:] if name in ("pos", "vel") else r[name]) for name in r}
            self_frames = {name: frames[name] + self.frames[name] for name in frames}
        else:
            self_frames = self.frames

        def stack(name: str, shape: tuple, dtype) -> np.ndarray:
            return np.asarray(r[name], dtype=dtype) if r[name] else np.zeros((0,) + shape, dtype)

        out = {
            "pos": np.asarray(r["pos"], np.float64), "vel": np.asarray(r["vel"], np.float64),
            "accel": stack("accel", (n, 2), np.float64), "moved": stack("moved", (n,), np.float64),
            "obstacle_hit": stack("obstacle_hit", (n,), bool), "robot_hit": stack("robot_hit", (n,), bool),
            "rejected": stack("rejected", (n,), bool), "coverage": np.asarray(r["coverage"], np.float64),
            "live": stack("live", (n,), bool), "failsafe": stack("failsafe", (n,), bool),
            "self_exp": self.self_exp, "grid": self.grid,
            "frame_tick": np.asarray(self_frames["tick"], np.int64),
        }
        if self_frames["tick"]:
            out["frame_union"] = np.asarray(self_frames["union"])
            out["frame_pos"] = np.asarray(self_frames["pos"])
        return out


def _pack_rows(rows: list) -> dict:
    a = np.asarray(rows) if len(rows) else np.zeros((0,))
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": np.ascontiguousarray(a).tobytes()}


def _unpack_rows(d: dict) -> list:
    a = np.frombuffer(d["data"], dtype=np.dtype(d["dtype"])).reshape(d["shape"])
    return [np.array(row) if a.ndim > 1 else a[i].item() for i, row in enumerate(a)] if len(a) else []


class Checkpointer:
    """Writes ``RUN_DIR/nodes/sim.ckpt`` (atomic: a temporary file, then ``os.replace``) after
    appending the record since the last checkpoint to ``sim.journal``; a crash between the two
    leaves a journal longer than the checkpoint says, cut back on resume."""

    def __init__(self, run_dir: Path, run_id: str, world: SimWorld) -> None:
        self.dir = results_dir(run_dir)
        self.path = self.dir / CHECKPOINT_FILE
        self.journal = self.dir / JOURNAL_FILE
        self.run_id, self.world = run_id, world
        self.fingerprint = world.fingerprint()
        self.written_to = 0           # ticks already in the journal
        self.journal_bytes = 0
        self.count = 0
        self.ms: list[float] = []
        self.bytes = 0

    def start(self, journal_bytes: int = 0, written_to: int = 0) -> None:
        """A fresh journal (or one cut back to what the restored checkpoint covers)."""
        with open(self.journal, "ab") as fh:
            fh.truncate(journal_bytes)
        self.journal_bytes, self.written_to = journal_bytes, written_to

    def write(self, counters: dict, tick_wall: list[float]) -> None:
        """Checkpoint the world at its current tick with the node's ``counters`` (JSON-able) and
        its wall time per tick (s; journalled with the record)."""
        t0 = time.perf_counter()
        w = self.world
        rows = w.rows(self.written_to, w.tick)
        rows["tick_wall"] = [float(v) for v in tick_wall[self.written_to: w.tick]]
        chunk = msgpack.packb(rows, use_bin_type=True)
        with open(self.journal, "ab") as fh:
            fh.write(chunk)
        self.journal_bytes += len(chunk)
        self.written_to = w.tick
        w.forget_before(w.tick)  # journalled: memory stays flat however long the run
        meta = {"v": 1, "t": "sim_checkpoint", "run_id": self.run_id, "fingerprint": self.fingerprint, "n": w.n,
                "tick": w.tick, "coverage": w.coverage, "journal_bytes": self.journal_bytes, "counters": counters,
                "wall": time.time()}
        buf = io.BytesIO()
        np.savez(buf, meta=np.frombuffer(json.dumps(meta, default=json_default).encode(), np.uint8), **w.state_arrays())
        data = buf.getvalue()
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_bytes(data)
        os.replace(tmp, self.path)
        self.count += 1
        self.bytes = len(data) + len(chunk)
        self.ms.append(1000 * (time.perf_counter() - t0))

    def chunks(self) -> list[dict]:
        """The journal's chunks written by this run so far (for :meth:`SimWorld.arrays`)."""
        raw = self.journal.read_bytes()[: self.journal_bytes]
        return list(msgpack.Unpacker(io.BytesIO(raw), raw=False, max_buffer_size=max(len(raw), 1 << 20)))

    def summary(self) -> dict:
        ms = np.asarray(self.ms)
        return {"count": self.count, "ms_median": float(np.median(ms)) if len(ms) else None,
                "ms_max": float(ms.max()) if len(ms) else None, "last_bytes": self.bytes,
                "checkpoint_file_bytes": self.path.stat().st_size if self.path.is_file() else None,
                "journal_bytes": self.journal_bytes}


def load_checkpoint(run_dir: Path, run_id: str, world: SimWorld) -> dict:
    """Restore ``world`` (fresh, of this run's scenario) from ``RUN_DIR/nodes/sim.ckpt``; returns
    the checkpoint's meta (tick, counters, journal size).  :class:`CheckpointError` (one line)
    when it is missing, damaged, or of another run or world."""
    path = results_dir(run_dir) / CHECKPOINT_FILE
    if not path.is_file():
        raise CheckpointError(f"no sim checkpoint {path} to resume from")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(arrays.pop("meta").tobytes())
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise CheckpointError(f"{path} is not a sim checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(meta, dict) or meta.get("t") != "sim_checkpoint" or meta.get("v") != 1:
        raise CheckpointError(f"{path} is not a sim checkpoint (v 1)")
    if meta.get("run_id") != run_id:
        raise CheckpointError(f"{path} is from run {meta.get('run_id')!r}, not {run_id!r}")
    if meta.get("fingerprint") != world.fingerprint() or meta.get("n") != world.n:
        raise CheckpointError(f"{path} is of another world (scenario or map differs from RUN_DIR/scenario.json)")
    missing = [k for k in [f"state_{n}" for n in _STATE_FIELDS] + ["self_exp"] if k not in arrays]
    if missing:
        raise CheckpointError(f"{path} lacks {missing}")
    journal = results_dir(run_dir) / JOURNAL_FILE
    size = int(meta["journal_bytes"])
    try:
        raw = journal.read_bytes()[:size]
    except OSError as exc:
        raise CheckpointError(f"the sim journal {journal} is not readable: {exc}") from None
    if len(raw) != size:
        raise CheckpointError(f"the sim journal {journal} is shorter ({len(raw)} B) than the checkpoint says ({size} B)")
    try:
        chunks = list(msgpack.Unpacker(io.BytesIO(raw), raw=False, max_buffer_size=max(size, 1 << 20)))
        world.restore(int(meta["tick"]), float(meta["coverage"]), arrays, chunks)
        meta["counters"]["tick_wall"] = [float(v) for c in chunks for v in c.get("tick_wall", [])]
    except CheckpointError:
        raise
    except (ValueError, KeyError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        raise CheckpointError(f"{path} / {journal.name} do not restore ({type(exc).__name__}: {exc})") from None
    return meta


# ----------------------------------------------------------------------------------------------
# the node


class _Sim:
    def __init__(self, opts: NodeOptions, shell: NodeShell, world: SimWorld, keystore: KeyStore, log) -> None:
        self.opts, self.shell, self.world, self.log = opts, shell, world, log
        self.k = shell.keys
        n = world.n
        self.n = n
        self.rejects = RejectCounter("sim", log)
        keys = keystore.keys(range(n))
        self.parsers = [MavlinkParser(r, "robot", key=keys[r], counter=self.rejects) for r in range(n)]
        self.encoders = [MavlinkEncoder(r, "sim", key=keys[r]) for r in range(n)]
        self.up_key = {self.k.mavlink_up(r): r for r in range(n)}
        self.sensor_key = [self.k.sensor(r) for r in range(n)]
        self.down_key = [self.k.mavlink_down(r) for r in range(n)]
        self.alive_robot = {self.k.alive(r): r for r in range(n)}
        self.alive_service = {self.k.alive_service(s): s for s in ("radio", "telemetry", "launcher")}
        self.alive = np.zeros(n, dtype=bool)      # token present now
        self.live = np.zeros(n, dtype=bool)       # in the run (got frames) this tick
        self.radio_alive = False
        self.radio_ready: set[int] = set()
        self.latest: list[Optional[Setpoint]] = [None] * n
        self.failsafe = np.zeros(n, dtype=np.int64)
        self.stale = np.zeros(n, dtype=np.int64)
        self.future = np.zeros(n, dtype=np.int64)
        self.heartbeats = np.zeros(n, dtype=np.int64)
        self.events: list[dict] = []
        self.stop_request: Optional[str] = None
        self.started = False
        self.tick_wall: list[float] = []
        self.world_msg: Optional[bytes] = None    # the current tick's ctl/world (repeated for a rejoining radio)
        self.ticks_without_radio = 0
        self.restarts = 0
        self.resumed_from: Optional[int] = None
        self.ckpt: Optional[Checkpointer] = None
        self.checkpoint_every = 0

    def counters(self) -> dict:
        """What a checkpoint keeps of the node (the world keeps the rest)."""
        return {"failsafe": self.failsafe.tolist(), "stale": self.stale.tolist(), "future": self.future.tolist(),
                "heartbeats": self.heartbeats.tolist(), "events": self.events, "restarts": self.restarts,
                "ticks_without_radio": self.ticks_without_radio}

    def restore_counters(self, c: dict) -> None:
        for name in ("failsafe", "stale", "future", "heartbeats"):
            getattr(self, name)[:] = np.asarray(c[name], np.int64)
        self.events = list(c.get("events", []))
        self.restarts = int(c.get("restarts", 0)) + 1
        self.ticks_without_radio = int(c.get("ticks_without_radio", 0))
        self.tick_wall = [float(v) for v in c.get("tick_wall", [])]  # load_checkpoint puts the journal's here

    # -- inputs ---------------------------------------------------------------------------
    def handle(self, item) -> None:
        if item is STOP:
            self.stop_request = self.stop_request or "terminated"
            return
        if isinstance(item, AliveEvent):
            self._alive(item)
            return
        if not isinstance(item, Received):
            return
        r = self.up_key.get(item.key)
        if r is not None:
            for msg in self.parsers[r].parse(item.payload):
                if isinstance(msg, Setpoint):
                    last = self.latest[r]
                    if last is None or msg.tick > last.tick:
                        self.latest[r] = msg
                    if msg.tick > self.world.tick:
                        self.future[r] += 1
                else:
                    self.heartbeats[r] += 1
            return
        if item.key == self.k.ready:
            with self.rejects.guard():
                ready = decode_ready(item.payload)
                if ready.role == "radio":
                    self.radio_ready = set(ready.robots)
            return
        if item.key == self.k.run:
            with self.rejects.guard():
                cmd = decode_control(item.payload)
                if isinstance(cmd, RunCommand) and cmd.op == "stop" and cmd.reason != "done":
                    self.log.info("stop requested on ctl/run (%s)", cmd.reason or "no reason")
                    self.stop_request = self.stop_request or f"stopped: {cmd.reason or 'ctl/run'}"
            return
        if item.key.startswith(self.k.prefix + "robot/"):
            try:
                parsed = self.k.parse(item.key)
            except KeyExprError as exc:
                self.rejects.reject(exc)
                return
            self.rejects.count("unknown_robot", f"robot {parsed.robot} on {item.key} (team of {self.n})")
            return
        # ctl/progress, ctl/world, ... are ours: ignore

    def _alive(self, ev: AliveEvent) -> None:
        r = self.alive_robot.get(ev.key)
        if r is not None:
            if ev.alive and not self.alive[r]:
                self.alive[r] = True
                if self.started:
                    self.log.warning("robot %d is back (tick %d): it rejoins", r, self.world.tick)
                    self.events.append({"tick": self.world.tick, "robot": r, "event": "rejoined", "wall": time.time()})
            elif not ev.alive and self.alive[r]:
                self.alive[r] = False
                if self.started:
                    self.log.warning("robot %d vanished at tick %d: treated as stopped", r, self.world.tick)
                    self.events.append({"tick": self.world.tick, "robot": r, "event": "lost", "wall": time.time()})
            return
        role = self.alive_service.get(ev.key)
        if role == "radio":
            if ev.alive and not self.radio_alive and self.started:
                self.log.warning("the radio is back at tick %d: repeating the world of this tick for it", self.world.tick)
                self.events.append({"tick": self.world.tick, "role": "radio", "event": "rejoined", "wall": time.time()})
                if self.world_msg is not None:
                    self.shell.put(self.k.world, self.world_msg)
            self.radio_alive = ev.alive
            if not ev.alive:
                self.radio_ready = set()
                if self.started:
                    self.log.warning("the radio vanished at tick %d", self.world.tick)
                    self.events.append({"tick": self.world.tick, "role": "radio", "event": "lost", "wall": time.time()})

    async def pump(self, timeout: Optional[float]) -> bool:
        """Handle one inbox item (waiting at most ``timeout``); False on timeout."""
        item = await self.shell.next(timeout)
        if item is None:
            return False
        self.handle(item)
        return True

    # -- startup ----------------------------------------------------------------------------
    async def startup(self) -> bool:
        opts, n = self.opts, self.n
        t0 = time.monotonic()
        last_log = t0
        need_subs = self.sensor_key + [self.k.world]
        while self.stop_request is None:
            everyone = self.alive.all() and self.radio_alive
            if everyone and self.radio_ready >= set(range(n)):
                if await self.shell.bridge.wait_subscribers(need_subs, timeout=0.5):
                    self.log.info("everyone is here (%d robots, radio): tick 0 after %.2f s", n, time.monotonic() - t0)
                    return True
            now = time.monotonic()
            if opts.startup_timeout is not None and now - t0 > opts.startup_timeout:
                self.log.error("startup timed out after %.0f s: robots %s missing, radio %s", now - t0,
                               np.flatnonzero(~self.alive).tolist(), "up" if self.radio_alive else "missing")
                self.stop_request = "startup_timeout"
                return False
            if now - last_log > 5.0:
                last_log = now
                self.log.info("waiting for robots %s%s", np.flatnonzero(~self.alive).tolist(),
                              "" if self.radio_alive else " and the radio")
            await self.pump(0.05)
        return False

    async def resume_startup(self) -> bool:
        """After ``--resume``: wait (at most ``RESUME_WAIT_S`` or the startup timeout) for the
        robots live at the checkpoint and the radio, and for their subscribers; then go on with
        whoever is there (a missing robot is lost, a missing radio is waited for by nobody)."""
        w = self.world
        want = np.asarray(w.rec["live"][-1], bool) if w.rec["live"] else np.ones(self.n, bool)
        limit = RESUME_WAIT_S if self.opts.startup_timeout is None else min(RESUME_WAIT_S, self.opts.startup_timeout)
        t0 = time.monotonic()
        while self.stop_request is None:
            if (self.alive >= want).all() and self.radio_alive:
                subs = [self.sensor_key[r] for r in np.flatnonzero(want)] + [self.k.world]
                if await self.shell.bridge.wait_subscribers(subs, timeout=0.5):
                    break
            if time.monotonic() - t0 > limit:
                self.log.warning("resume: robots %s%s missing after %.0f s: going on without them",
                                 np.flatnonzero(want & ~self.alive).tolist(), "" if self.radio_alive else " and the radio",
                                 limit)
                break
            await self.pump(0.05)
        if self.stop_request is not None:
            return False
        self.log.info("resumed at tick %d (restart %d) after %.2f s: robots %s, radio %s", w.tick, self.restarts,
                      time.monotonic() - t0, np.flatnonzero(self.alive).tolist(), "up" if self.radio_alive else "missing")
        self.events.append({"tick": w.tick, "role": "sim", "event": "resumed", "restart": self.restarts,
                            "wall": time.time()})
        return True

    # -- the loop ---------------------------------------------------------------------------
    def publish_tick(self) -> None:
        w = self.world
        k = w.tick
        origin, sensed, obstacles = w.sense()
        self.live = self.alive.copy()
        put = self.shell.put
        pos, vel = w.state.pos, w.state.vel
        live = np.flatnonzero(self.live)
        # what the agents wait for first (their frames), then the radio's world, then MAVLink
        for r in live:
            put(self.sensor_key[r], encode_sensor(k, r, pos[r], vel[r], origin[r], sensed[r], obstacles[r]))
        self.world_msg = encode_world(k, pos, self.live)
        put(self.k.world, self.world_msg)
        beat = k % HEARTBEAT_EVERY == 0
        for r in live:
            enc = self.encoders[r]
            # sign in the order of the payload: signing timestamps must increase along it
            frame = enc.heartbeat(k) + enc.position(k, pos[r], vel[r]) if beat else enc.position(k, pos[r], vel[r])
            put(self.down_key[r], frame)

    async def collect_lockstep(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = self.world.tick
        deadline = None if self.opts.deadline is None else time.monotonic() + self.opts.deadline
        latest, alive = self.latest, self.alive
        need = [int(r) for r in np.flatnonzero(self.live)]
        while self.stop_request is None:
            need = [r for r in need if alive[r] and (latest[r] is None or latest[r].tick != k)]
            if not need:
                break
            if deadline is None:
                await self.pump(None)
                continue
            timeout = deadline - time.monotonic()
            if timeout <= 0:
                break
            await self.pump(timeout)
        return self._accel(lambda sp: sp is not None and sp.tick == k)

    async def collect_realtime(self, until: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        while self.stop_request is None:
            left = until - time.monotonic()
            if left <= 0:
                break
            await self.pump(left)
        k = self.world.tick
        return self._accel(lambda sp: sp is not None and k - STALE_TICKS <= sp.tick <= k)

    def _accel(self, usable) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = self.world.tick
        accel = np.zeros((self.n, 2))
        failsafe = np.zeros(self.n, dtype=bool)
        for r in range(self.n):
            if not (self.live[r] and self.alive[r]):
                continue  # lost during the tick: stopped, not a failsafe
            sp = self.latest[r]
            if usable(sp):
                accel[r] = sp.accel
            else:
                failsafe[r] = True
                self.failsafe[r] += 1
                if self.failsafe[r] == 1 or self.failsafe[r] % 100 == 0:
                    self.log.warning("robot %d: no setpoint for tick %d (failsafe: zero acceleration; %d so far)",
                                     r, k, self.failsafe[r])
            if sp is not None and sp.tick < k and self.opts.clock == "lockstep":
                self.stale[r] += 1
        live = self.live & self.alive  # a robot that vanished during the tick is stopped now
        return accel, live, failsafe

    async def run(self) -> str:
        w = self.world
        realtime = self.opts.clock == "realtime"
        dt = self.world.sc.preset.world.dt
        self.started = True
        self.cpu0 = sum(os.times()[:2])
        reason = None
        next_tick = time.monotonic()
        t_start = time.monotonic()
        while reason is None:
            t0 = time.monotonic()
            self.publish_tick()
            if realtime:
                next_tick += dt
                accel, live, failsafe = await self.collect_realtime(next_tick)
            else:
                accel, live, failsafe = await self.collect_lockstep()
            if self.stop_request is not None:
                reason = self.stop_request
                break
            w.step(accel, live, failsafe)
            if not self.radio_alive:
                self.ticks_without_radio += 1
            self.tick_wall.append(time.monotonic() - t0)
            reason = w.done()
            if self.ckpt is not None and reason is None and w.tick % self.checkpoint_every == 0:
                self.ckpt.write(self.counters(), self.tick_wall)
            self.shell.put(self.k.progress, encode_progress(Progress(
                tick=w.tick, coverage=w.coverage, live=tuple(np.flatnonzero(live).tolist()),
                lost=tuple(np.flatnonzero(~self.alive).tolist()), failsafe=int(self.failsafe.sum()),
                done=reason is not None)))
        self.wall_s = time.monotonic() - t_start
        return reason

    async def shutdown(self, reason: str) -> None:
        """Tell everyone to stop (until their tokens are gone, at most a few seconds)."""
        self.started = False  # tokens vanishing now are processes ending, not robots lost
        # The reason travels with the command: a run ended by a signal ends everyone's status
        # as "terminated", whichever reaches a node first, the signal or this command.
        stop = encode_control(RunCommand(op="stop", reason="terminated" if reason == "terminated" else "done",
                                         tick=self.world.tick))
        put = self.shell.put
        t0 = time.monotonic()
        last = -1.0
        while time.monotonic() - t0 < 10.0:
            if time.monotonic() - last > 0.5:
                put(self.k.run, stop)
                last = time.monotonic()
            if not self.alive.any() and not self.radio_alive:
                break
            await self.pump(0.1)

    def summary(self, reason: str) -> dict:
        w = self.world
        lost = sorted({e["robot"] for e in self.events if e.get("event") == "lost" and "robot" in e})
        ticks = np.asarray(self.tick_wall)
        return {
            "status": "ok" if reason in ("coverage", "max_steps") else reason,
            "stop_reason": reason, "steps": w.tick, "coverage": w.coverage, "clock": self.opts.clock,
            "deadline_s": self.opts.deadline, "n_agents": self.n,
            "failsafe_per_robot": self.failsafe.tolist(), "failsafe": int(self.failsafe.sum()),
            "stale_setpoints_per_robot": self.stale.tolist(), "future_setpoints_per_robot": self.future.tolist(),
            "heartbeats_per_robot": self.heartbeats.tolist(),
            "lost_robots": lost, "alive_at_end": np.flatnonzero(self.alive).tolist(), "events": self.events,
            "rejects": self.rejects.snapshot(), "mavlink_accepted": [p.accepted for p in self.parsers],
            "rejected_commands": int(w.state.rejected_commands.sum()),
            "wall_s": round(getattr(self, "wall_s", 0.0), 3),
            "bytes_out": self.shell.bytes_out, "msgs_out": self.shell.msgs_out,
            "cpu_s": round(sum(os.times()[:2]), 3), "cpu_startup_s": getattr(self, "cpu0", None), "thread_cpu_s": thread_cpu(),
            "ticks_per_s": float(len(ticks) / ticks.sum()) if len(ticks) and ticks.sum() > 0 else None,
            "tick_ms_median": float(np.median(ticks) * 1000) if len(ticks) else None,
            "restarts": self.restarts, "resumed_from_tick": self.resumed_from,
            "ticks_without_radio": self.ticks_without_radio,
            "checkpoints": self.ckpt.summary() if self.ckpt is not None else None,
        }


def write_results(run_dir: Path, world: SimWorld, summary: dict, tick_wall=(), earlier: list[dict] = ()) -> None:
    out = results_dir(run_dir)
    tmp = out / "sim.tmp.npz"
    np.savez_compressed(tmp, tick_wall=np.asarray(tick_wall, np.float64), **world.arrays(earlier))
    tmp.replace(out / "sim.npz")
    write_json(out / "sim.json", summary)


async def run_sim(opts: NodeOptions, keys_dir: Optional[Path] = None, frame_every: int = 0, log=None,
                  checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY, resume: bool = False) -> int:
    """The sim node.  ``checkpoint_every``: ticks between checkpoints (0: none); ``resume``: go on
    from ``nodes/sim.ckpt`` (exit code 2 and one line when it cannot be used)."""
    import logging

    log = log or logging.getLogger("swarm.sim")
    sc = load_scenario(opts.run_dir)
    world = SimWorld(sc, frame_every=frame_every)
    meta = None
    if resume:
        try:
            meta = load_checkpoint(opts.run_dir, opts.run_id, world)
        except CheckpointError as exc:
            log.error("%s", exc)
            return 2
    try:
        store = KeyStore(keys_dir or opts.run_dir / "keys")
        store.keys(range(world.n))
    except KeyStoreError as exc:
        log.error("%s", exc)
        return 2
    async with NodeShell(opts, "sim", log) as shell:
        sim = _Sim(opts, shell, world, store, log)
        if checkpoint_every:
            sim.checkpoint_every = int(checkpoint_every)
            sim.ckpt = Checkpointer(opts.run_dir, opts.run_id, world)
            sim.ckpt.start(int(meta["journal_bytes"]) if meta else 0, world.tick)
        if meta is not None:
            sim.restore_counters(meta["counters"])
            sim.resumed_from = world.tick
            log.warning("resuming from the checkpoint of tick %d (restart %d)", world.tick, sim.restarts)
        k = shell.keys
        shell.inbox.add(k.all_mavlink_up)
        shell.inbox.add(k.ready)
        shell.inbox.add(k.run)
        shell.inbox.add_alive(k.all_alive)
        shell.bridge.declare_alive(k.alive_service("sim"))
        write_json(results_dir(opts.run_dir) / "sim.ready", {"pid": os.getpid(), "listen": list(opts.transport.listen or ())})
        for key in sim.sensor_key + sim.down_key + [k.world, k.progress, k.run]:
            shell.bridge.publisher(key)
        log.info("sim up: run %s, %d robots, %s, deadline %s, listening %s", opts.run_id, world.n, opts.clock,
                 "none" if opts.deadline is None else f"{opts.deadline:g} s", list(opts.transport.listen or ()))
        ok = await (sim.resume_startup() if meta is not None else sim.startup())
        reason = await sim.run() if ok else (sim.stop_request or "startup_failed")
        log.info("stopping after %d ticks (%s), coverage %.1f%%", world.tick, reason, 100 * world.coverage)
        summary = sim.summary(reason)
        write_results(opts.run_dir, world, summary, sim.tick_wall,
                      sim.ckpt.chunks() if sim.ckpt is not None and world.rec_from else ())
        await sim.shutdown(reason)
    return 0 if summary["status"] in ("ok", "terminated") or summary["status"].startswith("stopped") else 1
