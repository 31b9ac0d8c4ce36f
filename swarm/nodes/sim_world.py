"""The world of the distributed sim (:class:`SimWorld`: the world half of the embedded team
loop, without minds) and its checkpoints: :class:`Checkpointer` writes ``nodes/sim.ckpt``
atomically after appending the per-tick record to ``nodes/sim.journal``; :func:`load_checkpoint`
restores a fresh world from them (see :mod:`swarm.nodes.sim_node`, "Restarts")."""

from __future__ import annotations

import hashlib
import io
import json
import os
import time
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from agents import bitmaps
from agents.team import run_seeds
from sim import kinematics, sensing
from sim.spawn import start_positions

from ..scenario import Scenario, build_grid
from .common import json_default, results_dir

__all__ = ["SimWorld", "or_windows", "CheckpointError", "Checkpointer", "load_checkpoint", "CHECKPOINT_FILE", "JOURNAL_FILE"]

CHECKPOINT_FILE = "sim.ckpt"
"""``RUN_DIR/nodes/`` file: the latest sim checkpoint (npz, written atomically)."""
JOURNAL_FILE = "sim.journal"
"""``RUN_DIR/nodes/`` file: the per-tick record, appended in chunks at each checkpoint (msgpack)."""
_ROW_FIELDS = ("accel", "moved", "obstacle_hit", "robot_hit", "rejected", "coverage", "live", "failsafe")
_STATE_FIELDS = ("pos", "vel", "distance", "obstacle_collisions", "robot_collisions", "rejected_commands")


class CheckpointError(ValueError):
    """A sim checkpoint that cannot be used (missing, damaged, another run's); one-line message."""


def or_windows(maps: np.ndarray, width: int, origin: np.ndarray, sensed: np.ndarray) -> None:
    """In place, for every robot at once: ``maps[i][r, c] |= sensed[i]`` over its window.

    ``maps``: (n, H, Wq) uint64 packed maps (:mod:`agents.bitmaps`), C-contiguous, ``width``
    cells wide; ``origin``: (n, 2) int, the (row, col) map cell of each window's top-left corner
    (a window may reach outside the map: its part outside is dropped); ``sensed``: (n, p, p)
    bool.  The same bits as :func:`agents.bitmaps.or_region` on each robot's clipped window,
    with no Python loop over robots: each window row is packed from bit 0, shifted to its first
    word's bit offset, and OR-ed word by word.
    """
    n, h, wq = maps.shape
    if not maps.flags.c_contiguous:
        raise ValueError("or_windows() writes through a flat view: maps must be C-contiguous")
    sensed = np.asarray(sensed, dtype=bool)
    if n == 0 or sensed.size == 0:
        return
    p = sensed.shape[-1]
    origin = np.asarray(origin).reshape(n, 2).astype(np.int64)
    d = np.arange(p)
    rows = origin[:, :1] + d  # (n, p) map row of each window row
    cols = origin[:, 1:] + d  # (n, p) map column of each window column
    seen = sensed & ((rows >= 0) & (rows < h))[:, :, None] & ((cols >= 0) & (cols < int(width)))[:, None, :]
    q0 = np.floor_divide(origin[:, 1], 64)  # (n,) first word of each window (may be < 0)
    lead = (origin[:, 1] - 64 * q0).astype(np.uint64)[:, None, None]  # bit offset, 0..63
    wpp = bitmaps.words_per_row(p)
    buf = np.zeros((n, p, 64 * wpp), dtype=bool)
    buf[:, :, :p] = seen
    packed = bitmaps.pack(buf)  # (n, p, wpp), each window row from bit 0
    # shift each row to its bit offset: word k spills its high bits into word k + 1
    words = np.zeros((n, p, wpp + 1), dtype=np.uint64)
    words[..., :wpp] = packed << lead
    spill = packed >> ((np.uint64(64) - lead) % np.uint64(64))
    words[..., 1:] |= np.where(lead == 0, np.uint64(0), spill)
    # a word with a bit set lies on the map (``seen`` holds map cells only), and (robot, row,
    # word) are distinct, so the fancy-indexed read-modify-write is exact
    at = ((np.arange(n)[:, None, None] * h + rows[:, :, None]) * wq + (q0[:, None] + np.arange(wpp + 1))[:, None, :])
    nz = words != 0
    flat = maps.reshape(-1)
    flat[at[nz]] |= words[nz]


class SimWorld:
    """The world of one run, stepped tick by tick; pure (no I/O), deterministic.

    ``sense()`` then ``step(accel, live)`` per tick; the arrays of :meth:`arrays` hold the
    trajectory and what :class:`sim.metrics.EpisodeRecorder` needs to summarise the episode.
    The robots start where ``sc.spawn`` says, drawn from the run's spawn stream exactly as the
    embedded team draws them (:func:`sim.spawn.start_positions`; SpawnError if impossible).
    """

    def __init__(self, sc: Scenario, grid: np.ndarray | None = None, frame_every: int = 0) -> None:
        cfg = sc.preset
        self.sc = sc
        self.n = int(sc.n_agents)
        self.grid = np.asarray(build_grid(sc) if grid is None else grid, dtype=bool)
        self.forbidden = kinematics.forbidden_grid(self.grid, cfg.world.collision_radius)
        streams = run_seeds(sc.seed)
        self._sensor_seed = streams["sensor"]
        self.robots: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        """Per robot, the others its sensor saw at the last :meth:`sense`:
        :func:`sim.sensing.sense_robots`'s ``(ids, position, velocity)``; None when robot
        sensing is off."""
        pos = start_positions(sc.spawn, self.n, self.grid, cfg.world, np.random.default_rng(streams["spawn"]),
                              forbidden=self.forbidden)
        self.state = kinematics.RobotState.at_rest(pos)
        self.spawn_state = self.state
        h, w = self.grid.shape
        self.self_exp = np.zeros((self.n, h, bitmaps.words_per_row(w)), dtype=np.uint64)
        self.tick = 0
        self.coverage = 0.0
        self.frame_every = int(frame_every)
        self._patches: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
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
        """Sensor windows of every robot at the current tick (obstacles as reported: misread
        when the sensor is imperfect, from the run's ``sensor`` stream as the embedded team
        draws them); updates the self exploration maps and the coverage (what ``Minds.sense``
        + ``EmbeddedTeam`` compute).  The other robots each one senses are in :attr:`robots`."""
        seen = sensing.observe(self.grid, self.state.pos, self.state.vel, self.sc.preset.world, self.tick,
                               self._sensor_seed)
        origin, sensed, obstacles = seen.origin, seen.sensed, seen.obstacles
        self.robots = seen.robots
        or_windows(self.self_exp, self.grid.shape[1], origin, sensed)
        union = np.bitwise_or.reduce(self.self_exp, axis=0)
        self.coverage = float(bitmaps.popcount(union)) / self.grid.size
        self._union = union
        self._patches = (origin, sensed, obstacles)
        return origin, sensed, obstacles

    def step(self, accel: np.ndarray, live: np.ndarray, failsafe: np.ndarray | None = None) -> kinematics.StepResult:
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
        rec: dict[str, list] = {name: [] for name in self.rec}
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

    def done(self) -> str | None:
        ep = self.sc.preset.episode
        if self.coverage >= ep.stop_coverage and self.tick > 0:
            return "coverage"
        if self.tick >= ep.max_steps:
            return "max_steps"
        return None

    def arrays(self, earlier: Sequence[dict] = ()) -> dict[str, np.ndarray]:
        """The whole episode's record as arrays; ``earlier``: the journal chunks of the ticks
        before :attr:`rec_from` (consecutive from tick 0; needed once memory was spilled)."""
        n, r = self.n, self.rec
        if self.rec_from:
            got = sum(int(c["t1"]) - int(c["t0"]) for c in earlier if int(c["t1"]) <= self.rec_from)
            if got != self.rec_from:
                raise ValueError(f"arrays() needs the journal of ticks 0..{self.rec_from - 1}, got {got} ticks")
            old: dict[str, list] = {name: [] for name in r}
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
        np.savez(buf, meta=np.frombuffer(json.dumps(meta, default=json_default).encode(), np.uint8),
                 **w.state_arrays())  # type: ignore[arg-type]  # numpy's stubs type **kwds against its keyword-only parameters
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
