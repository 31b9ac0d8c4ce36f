"""Per-tick recordings of an agent's inputs and outputs (``swarm agent --record``) and their
offline replay through the same :class:`~swarm.nodes.agent_core.AgentCore`."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgpack

from ..scenario import Scenario
from ..wire.share import encode_share
from .agent_checkpoint import decode_checkpoint
from .agent_core import AgentCore, StepOutput

__all__ = ["Recorder", "read_recording", "ReplayResult", "replay", "verify_recording"]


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


def read_recording(path: Path) -> tuple[dict, Iterator[dict]]:
    """(header, iterator over tick records) of a recording; a record cut off by a crash ends it."""
    fh = open(path, "rb")
    unpacker = msgpack.Unpacker(fh, raw=False, max_buffer_size=64 * 1024 * 1024)
    try:
        header = next(unpacker)
    except StopIteration:
        fh.close()
        raise ValueError(f"{path} is empty") from None
    if not isinstance(header, dict) or header.get("t") != "agent_recording":
        fh.close()
        raise ValueError(f"{path} is not an agent recording")

    def records() -> Iterator[dict]:
        try:
            yield from unpacker
        except (msgpack.OutOfData, ValueError):
            return
        finally:
            fh.close()

    return header, records()


@dataclass
class ReplayResult:
    robot: int
    ticks: list[int] = field(default_factory=list)
    outputs: list[StepOutput] = field(default_factory=list)
    mismatches: list[tuple[int, str]] = field(default_factory=list)
    core: AgentCore | None = None


def replay(path: Path, scenario: Scenario | None = None, controller=None, codec=None) -> ReplayResult:
    """Re-run a robot's mind offline from its recording; compares every output (setpoint,
    target, share message bytes) with what the process sent and lists the mismatches.
    ``scenario`` defaults to the one stored in the recording; pass ``controller`` to debug a
    changed one against the same inputs."""
    from ..scenario import Scenario as _Sc

    header, records = read_recording(path)
    sc = scenario if scenario is not None else _Sc.from_dict(header["scenario"])
    core = AgentCore(sc, header["robot"], codec=codec, controller=controller, shape=tuple(header["shape"]))
    if header.get("checkpoint") is not None:  # a restarted robot's recording: from its checkpoint on
        core.restore(decode_checkpoint(header["checkpoint"], robot=core.robot, where=f"checkpoint in {path}"))
    result = ReplayResult(robot=core.robot, core=core)
    for rec in records:
        frame, msgs = core.decode_inputs(rec["sensor"], rec["rx"])
        out = core.step(frame, msgs)
        result.ticks.append(out.tick)
        result.outputs.append(out)
        if out.sent.astype("<f8").tobytes() != rec["sent"]:
            result.mismatches.append((out.tick, "setpoint"))
        if out.target.astype("<f8").tobytes() != rec["target"]:
            result.mismatches.append((out.tick, "target"))
        if encode_share(out.share) != rec["share"]:
            result.mismatches.append((out.tick, "share"))
    return result


def verify_recording(path: Path) -> ReplayResult:
    """:func:`replay` that raises AssertionError on the first mismatch."""
    result = replay(path)
    if result.mismatches:
        raise AssertionError(f"replay of {path} differs at {result.mismatches[:5]}")
    return result
