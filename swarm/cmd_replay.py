"""``swarm replay DIR --robot K``: re-run robot K's mind from its recording and check it decides
what it decided in the run.

A distributed run with ``--record`` leaves every tick's inputs (sensor frame, radio bundles) and
outputs (setpoint, target, share message) of robot K in ``DIR/nodes/agent-K.rec`` (and one
``agent-K.restart-N.rec`` per restart, whose header holds the checkpoint it continued from).
The replay feeds the recorded inputs to a fresh mind and compares every output, bit for bit.

Exit code 0 when every output matches; 1 with one line naming the first mismatching tick
otherwise (a changed recording, or a mind that no longer decides the same); 2 for a directory
that is not a run, a robot outside the team, or a file that is not a recording.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from .args import nonneg_int
from .errors import UsageError

__all__ = ["register", "main", "recordings_of"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="re-run a recorded robot's mind and check its outputs match",
                       description=__doc__)
    p.add_argument("run_dir", metavar="DIR", help="run directory of a run recorded with --record")
    p.add_argument("--robot", type=nonneg_int, required=True, metavar="K", help="the robot to replay")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True, help="show a progress bar on stderr (default: on)")
    p.set_defaults(func=main)


def recordings_of(run_dir: Path, robot: int) -> list[Path]:
    """Robot ``robot``'s recordings in ``run_dir/nodes``: ``agent-K.rec``, then its restarts'
    ``agent-K.restart-N.rec`` in the order of N."""
    nodes = Path(run_dir) / "nodes"
    first = nodes / f"agent-{robot}.rec"
    pattern = re.compile(rf"agent-{robot}\.restart-(\d+)\.rec$")
    restarts = sorted((int(m.group(1)), p) for p in nodes.glob(f"agent-{robot}.restart-*.rec")
                      if (m := pattern.match(p.name)))
    return ([first] if first.is_file() else []) + [p for _, p in restarts]


def _team_size(run_dir: Path) -> int:
    path = run_dir / "scenario.json"
    try:
        return int(json.loads(path.read_text())["n_agents"])
    except (OSError, ValueError, KeyError, TypeError):
        raise UsageError(f"{run_dir} is not a run directory (no readable scenario.json)") from None


def main(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .nodes.agent_replay import recording_header, replay

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise UsageError(f"{run_dir}: no such run directory")
    n = _team_size(run_dir)
    k = int(args.robot)
    if k >= n:
        raise UsageError(f"--robot {k} names no robot (robots are 0..{n - 1})")
    paths = recordings_of(run_dir, k)
    if not paths:
        raise UsageError(f"{run_dir} holds no recording of robot {k} (nodes/agent-{k}.rec; "
                         f"record one with swarm run --runtime distributed --record)")
    for path in paths:
        try:
            header = recording_header(path)
        except (OSError, ValueError) as exc:
            raise UsageError(str(exc)) from None
        if header.get("robot") != k:
            raise UsageError(f"{path} is robot {header.get('robot')!r}'s recording, not robot {k}'s")
    expected = None
    try:
        agent = json.loads((run_dir / "nodes" / f"agent-{k}.json").read_text())
        if len(paths) == 1 and not agent.get("restarts"):
            expected = int(agent["ticks"])
    except (OSError, ValueError, KeyError, TypeError):
        pass  # no summary (the robot crashed): nothing to hold the length against
    ticks = 0
    for path in paths:
        with tqdm(total=expected, desc=f"replay robot {k}", unit="tick", disable=not args.progress,
                  leave=False) as bar:
            try:
                result = replay(path, on_tick=lambda _t: bar.update(1))
            except (KeyError, TypeError, ValueError) as exc:  # CheckpointError is a ValueError
                raise UsageError(f"{path}: its header does not rebuild robot {k}'s mind ({exc})") from None
        ticks += len(result.ticks)
        if result.mismatches:
            print(f"robot {k}: {path.name}: {result.notes[0]} (first of {len(result.mismatches)} "
                  f"mismatching outputs over {len(result.ticks)} ticks)")
            return 1
        span = f"ticks {result.ticks[0]}..{result.ticks[-1]}" if result.ticks else "no ticks"
        print(f"robot {k}: {path.name}: {len(result.ticks)} ticks replayed ({span}): setpoint, target and share "
              f"message match every tick")
    if expected is not None and ticks != expected:
        print(f"robot {k}: the recording holds {ticks} ticks, the robot acted on {expected} (a recording cut short)")
        return 1
    print(f"robot {k}: replay matches ({ticks} ticks from {len(paths)} recording{'s' if len(paths) > 1 else ''})")
    return 0
