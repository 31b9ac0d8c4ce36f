"""Per-tick recordings of an agent's inputs and outputs (``swarm agent --record``) and their
offline replay through the same :class:`~swarm.nodes.agent_core.AgentCore`."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from ..scenario import Scenario
from ..wire.rejects import WireError
from ..wire.share import encode_share
from .agent_checkpoint import decode_checkpoint
from .agent_core import AgentCore, StepOutput

__all__ = ["Recorder", "read_recording", "recording_header", "ReplayResult", "replay", "verify_recording"]


class Recorder:
    """Appends one msgpack record per tick to ``path`` (a header record first)."""

    def __init__(self, path: Path, core: AgentCore, checkpoint: bytes | None = None) -> None:
        """``checkpoint``: the bytes of the checkpoint a restarted robot continued from (kept in
        the header, so :func:`replay` restores the same mind first)."""
        self.path = Path(path)
        self.fh = open(self.path, "wb")
        header = {"v": 1, "t": "agent_recording", "robot": core.robot, "scenario": core.sc.to_dict(),
                  "shape": list(core.shape)}
        if checkpoint is not None:
            header["checkpoint"] = checkpoint
        self._write(header)

    def _write(self, obj: dict) -> None:
        self.fh.write(msgpack.packb(obj, use_bin_type=True))

    def tick(self, sensor: bytes, bundles: list[bytes], out: StepOutput, share: bytes) -> None:
        self._write({"tick": out.tick, "sensor": sensor, "rx": list(bundles),
                     "sent": out.sent.astype("<f8").tobytes(), "target": out.target.astype("<f8").tobytes(),
                     "share": share})
        self.fh.flush()

    def close(self) -> None:
        self.fh.close()


def _open(path: Path):
    """(open file, msgpack unpacker past the header, header) of a recording; ValueError (one
    line, the file closed) when ``path`` is empty or not an agent recording."""
    fh = open(path, "rb")
    unpacker = msgpack.Unpacker(fh, raw=False, max_buffer_size=64 * 1024 * 1024)
    try:
        header = next(unpacker)
    except StopIteration:
        fh.close()
        raise ValueError(f"{path} is empty") from None
    except Exception:  # msgpack's errors for bytes that are not msgpack (FormatError, StackError, ...)
        fh.close()
        raise ValueError(f"{path} is not an agent recording") from None
    if not isinstance(header, dict) or header.get("t") != "agent_recording":
        fh.close()
        raise ValueError(f"{path} is not an agent recording")
    return fh, unpacker, header


def read_recording(path: Path) -> tuple[dict, Iterator[dict]]:
    """(header, iterator over tick records) of a recording; a record cut off by a crash ends it.
    ValueError (one line) when ``path`` is empty or not an agent recording."""
    fh, unpacker, header = _open(path)

    def records() -> Iterator[dict]:
        try:
            yield from unpacker
        except (msgpack.OutOfData, ValueError):
            return
        finally:
            fh.close()

    return header, records()


def recording_header(path: Path) -> dict:
    """The header record of a recording (robot, scenario, shape); ValueError as
    :func:`read_recording`."""
    fh, _, header = _open(path)
    fh.close()
    return header


@dataclass
class ReplayResult:
    """What :func:`replay` found: the ticks replayed, the outputs, and the mismatches as
    ``(tick, what)`` (``what``: ``setpoint``, ``target``, ``share``, ``tick``, ``input`` or
    ``record``) with one line each in ``notes`` (same order)."""

    robot: int
    ticks: list[int] = field(default_factory=list)
    outputs: list[StepOutput] = field(default_factory=list)
    mismatches: list[tuple[int, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    core: AgentCore | None = None

    def mismatch(self, tick: int, what: str, note: str) -> None:
        self.mismatches.append((int(tick), what))
        self.notes.append(note)


def _vec(raw: bytes) -> str:
    return "[" + ", ".join(f"{v:.9g}" for v in np.frombuffer(raw, "<f8")) + "]"


def replay(path: Path, scenario: Scenario | None = None, controller=None, codec=None,
           on_tick: Callable[[int], None] | None = None) -> ReplayResult:
    """Re-run a robot's mind offline from its recording; compares every output (setpoint,
    target, share message bytes, tick) with what the process sent and lists the mismatches.
    ``scenario`` defaults to the one stored in the recording; pass ``controller`` to debug a
    changed one against the same inputs.  ``on_tick(tick)`` after each record (progress).
    A record whose inputs do not decode, or that lacks a field, is a mismatch and is skipped."""
    from ..scenario import Scenario as _Sc

    header, records = read_recording(path)
    sc = scenario if scenario is not None else _Sc.from_dict(header["scenario"])
    core = AgentCore(sc, header["robot"], codec=codec, controller=controller, shape=tuple(header["shape"]))
    if header.get("checkpoint") is not None:  # a restarted robot's recording: from its checkpoint on
        core.restore(decode_checkpoint(header["checkpoint"], robot=core.robot, where=f"checkpoint in {path}"))
    result = ReplayResult(robot=core.robot, core=core)
    last = -1
    for rec in records:
        tick = rec.get("tick", last + 1) if isinstance(rec, dict) else last + 1
        try:
            sensor, rx, sent, target, share = rec["sensor"], rec["rx"], rec["sent"], rec["target"], rec["share"]
            frame, msgs = core.decode_inputs(sensor, list(rx))
        except WireError as exc:
            result.mismatch(tick, "input", f"tick {tick}: recorded inputs do not decode ({exc})")
            last = tick
            continue
        except (KeyError, TypeError, ValueError) as exc:
            result.mismatch(tick, "record", f"tick {tick}: malformed record ({type(exc).__name__}: {exc})")
            last = tick
            continue
        out = core.step(frame, msgs)
        last = out.tick
        result.ticks.append(out.tick)
        result.outputs.append(out)
        if out.tick != tick:
            result.mismatch(out.tick, "tick", f"tick {out.tick}: the record says tick {tick}, its sensor frame "
                                              f"tick {out.tick}")
        got = out.sent.astype("<f8").tobytes()
        if got != sent:
            result.mismatch(out.tick, "setpoint", f"tick {out.tick}: setpoint differs (recorded {_vec(sent)}, "
                                                  f"replayed {_vec(got)})")
        got = out.target.astype("<f8").tobytes()
        if got != target:
            result.mismatch(out.tick, "target", f"tick {out.tick}: target differs (recorded {_vec(target)}, "
                                                f"replayed {_vec(got)})")
        got = encode_share(out.share)
        if got != share:
            result.mismatch(out.tick, "share", f"tick {out.tick}: share message differs ({len(share)} B recorded, "
                                               f"{len(got)} B replayed)")
        if on_tick is not None:
            on_tick(out.tick)
    return result


def verify_recording(path: Path) -> ReplayResult:
    """:func:`replay` that raises AssertionError on the first mismatch."""
    result = replay(path)
    if result.mismatches:
        raise AssertionError(f"replay of {path} differs at {result.mismatches[:5]}")
    return result
