"""Robot checkpoints of the agent node: what a restarted ``swarm agent --resume``
continues from, written atomically every ``--checkpoint-every`` ticks.  Format and rules in
:mod:`swarm.nodes.agent_node`'s docstring ("Checkpoints and restart")."""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["CHECKPOINT_EVERY", "CHECKPOINT_FORMAT", "Checkpoint", "CheckpointError", "checkpoint_path",
           "encode_checkpoint", "decode_checkpoint", "write_checkpoint", "read_checkpoint", "restart_seed"]

CHECKPOINT_FORMAT = "swarm-agent-checkpoint/1"
CHECKPOINT_EVERY = 10
"""Default ticks between an agent's checkpoints (1 s at dt = 0.1 s): a restart loses at most
that many ticks of map data."""
_HISTORY = ("ticks", "targets", "sent")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (unreadable, another run's or robot's, wrong shapes)."""


def restart_seed(seed: int, robot: int, tick: int) -> int:
    """Seed of a restarted robot's controller: from the run ``seed``, the ``robot`` id and the
    restored ``tick`` (-1: restarted without a checkpoint); never the run's own streams."""
    ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x52535452, int(robot), int(tick) + 1])
    return int(ss.generate_state(1, np.uint32)[0])


def checkpoint_path(run_dir: Path, robot: int) -> Path:
    """``RUN_DIR/nodes/agent-K.ckpt``."""
    return Path(run_dir) / "nodes" / f"agent-{int(robot)}.ckpt"


@dataclass
class Checkpoint:
    """What a restarted agent continues from: the mind after acting on ``tick``.

    ``state``: :meth:`agents.mind.Minds.state_dict`; ``counters``: the node's counters (JSON
    values); ``history``: ``ticks`` (T,) int64, ``targets`` and ``sent`` (T, 2) float64 per
    tick acted on; ``restarts``: how many times the robot was restarted before this state;
    ``restores``: one dict per earlier restore (``restored_tick``, ``first_tick``, ``wall``)."""

    run_id: str
    robot: int
    tick: int
    state: dict[str, np.ndarray]
    counters: dict = field(default_factory=dict)
    history: dict[str, np.ndarray] = field(default_factory=dict)
    restarts: int = 0
    restores: list = field(default_factory=list)


def encode_checkpoint(ckpt: Checkpoint) -> bytes:
    """``np.savez`` (uncompressed) bytes: the arrays plus a ``meta`` JSON record (format tag,
    run id, robot, tick, counters)."""
    meta = {"format": CHECKPOINT_FORMAT, "run_id": ckpt.run_id, "robot": int(ckpt.robot), "tick": int(ckpt.tick),
            "restarts": int(ckpt.restarts), "counters": ckpt.counters, "restores": ckpt.restores,
            "state": sorted(ckpt.state), "history": sorted(ckpt.history)}
    arrays = {f"state.{k}": v for k, v in ckpt.state.items()}
    arrays.update({f"history.{k}": v for k, v in ckpt.history.items()})
    buf = io.BytesIO()
    np.savez(buf, meta=np.frombuffer(json.dumps(meta, default=_json_value).encode(), np.uint8),
             **arrays)  # type: ignore[arg-type]  # numpy's stubs type **kwds against its keyword-only parameters
    return buf.getvalue()


def _json_value(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    raise TypeError(f"{type(o).__name__} in a checkpoint record")


def write_checkpoint(path: Path, ckpt: Checkpoint) -> int:
    """Write ``ckpt`` to ``path`` atomically (temporary file, ``os.replace``): a reader,
    or a process restarted after a crash at any instant, sees the old checkpoint or the new
    one, never half of one.  Returns the size in bytes.

    No fsync: the fault model is a process dying (its written pages stay in the page cache),
    not the machine; an fsync cost 5-15 ms here, once a second per robot, on the tick's path."""
    data = encode_checkpoint(ckpt)
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)
    return len(data)


def decode_checkpoint(data: bytes, run_id: str | None = None, robot: int | None = None,
                      where: str = "checkpoint") -> Checkpoint:
    """Parse checkpoint bytes; with ``run_id`` / ``robot``, one of another run or robot is
    refused.  Raises :class:`CheckpointError` with a one-line reason."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            files = {name: z[name] for name in z.files}
    except Exception as exc:  # zipfile.BadZipFile, EOFError, ValueError, OSError, ...
        raise CheckpointError(f"{where} is unreadable (truncated or not a checkpoint: "
                              f"{type(exc).__name__}: {exc})") from None
    try:
        meta = json.loads(files.pop("meta").tobytes().decode())
        assert isinstance(meta, dict)
    except Exception:
        raise CheckpointError(f"{where} has no valid meta record (not a checkpoint)") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{where} has format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
    if run_id is not None and meta.get("run_id") != run_id:
        raise CheckpointError(f"{where} is of run {meta.get('run_id')!r}, not of this run {run_id!r}")
    if robot is not None and meta.get("robot") != int(robot):
        raise CheckpointError(f"{where} is robot {meta.get('robot')!r}'s, not robot {robot}'s")
    state_names, history_names = list(meta.get("state", [])), list(meta.get("history", []))
    lost = ([k for k in state_names if f"state.{k}" not in files]
            + [k for k in history_names if f"history.{k}" not in files])
    if lost or not isinstance(meta.get("tick"), int):
        raise CheckpointError(f"{where} is incomplete (missing {', '.join(lost) or 'tick'})")
    state = {k: files[f"state.{k}"] for k in state_names}
    history = {k: files[f"history.{k}"] for k in history_names}
    return Checkpoint(run_id=str(meta["run_id"]), robot=int(meta["robot"]), tick=int(meta["tick"]), state=state,
                      counters=dict(meta.get("counters") or {}), history=history,
                      restarts=int(meta.get("restarts", 0)), restores=list(meta.get("restores") or []))


def read_checkpoint(path: Path, run_id: str | None = None, robot: int | None = None) -> Checkpoint:
    """:func:`decode_checkpoint` of the file ``path`` (never modifies it)."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc.strerror or exc}") from None
    return decode_checkpoint(data, run_id, robot, where=f"checkpoint {path}")
