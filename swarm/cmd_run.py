"""``swarm run``: one exploration episode, embedded (one process) or distributed (processes).

Writes into ``--out DIR``: ``metrics.json``, ``scenario.json``, ``coverage.png`` and
``animation.gif`` (the ground map with explored cells and robots beside one robot's four
maps, like the paper's Fig. 8) and, with ``--faults FILE.toml`` (:mod:`swarm.faultplan`),
``faults_timeline.jsonl``: every fault as it landed (also ``metrics.json``'s ``faults_timeline``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from .args import add_scenario_args, bytes_rate, nonneg_int, positive_int, sensor_rate
from .episode import frame_every_for, run_embedded, summary_line, write_outputs
from .errors import UsageError
from .mcap_record import MAP_EVERY
from .scenario import CODECS, PLANNERS, Scenario, scenario_from_args

__all__ = ["register", "SCENARIO_OPTIONS"]

SCENARIO_OPTIONS = ("preset", "difficulty", "seed", "map", "unfamiliar", "loss", "latency", "noise", "trust",
                    "line_of_sight", "planner", "agents", "codec", "max_steps", "spawn", "robot_sensing", "sensor_fp",
                    "sensor_fn", "bandwidth", "channel", "faults")
"""The options a ``scenario.json`` fixes (:meth:`swarm.scenario.Scenario.to_dict`)."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run one exploration episode", description=__doc__)
    p.add_argument("--runtime", choices=("embedded", "distributed"), default="embedded")
    p.add_argument("--planner", choices=PLANNERS, default="utility")
    p.add_argument("--agents", type=positive_int, default=10, help="number of robots N (>= 1)")
    p.add_argument("--codec", choices=CODECS, default="lossless", help="how self maps travel on the radio")
    p.add_argument("--max-steps", type=positive_int, default=None, help="tick limit (default: the preset's 9000)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--frame-every", type=nonneg_int, default=None, help="ticks between animation frames (0: no animation)")
    p.add_argument("--watch", type=nonneg_int, default=0, help="robot whose four maps the animation shows")
    p.add_argument("--mcap", default=None, metavar="FILE",
                   help="also record the run as MCAP (Foxglove, the mcap CLI; see docs/recordings.md), both runtimes")
    p.add_argument("--mcap-map-every", type=positive_int, default=MAP_EVERY, metavar="T",
                   help="ticks between two recordings of each robot's maps in the MCAP file")
    p.add_argument("--scenario", default=None, metavar="FILE",
                   help="re-run the scenario a run wrote (RUN_DIR/scenario.json): it replaces the scenario options "
                        "(preset, map, seed, radio, planner, agents, codec, max steps, spawn), which must not be given too")
    add_scenario_args(p)
    p.add_argument("--bandwidth", type=bytes_rate, default=None, metavar="B",
                   help="radio airtime budget of each transmitter (bytes/s; default: unlimited, the paper's radio)")
    p.add_argument("--channel", type=bytes_rate, default=None, metavar="C",
                   help="radio capacity around each receiver, shared by every robot within its range "
                        "(bytes/s; default: unlimited)")
    p.add_argument("--faults", default=None, metavar="FILE.toml",
                   help="fault timeline: [[event]] tables with tick = K and loss/noise/latency/bandwidth/channel/"
                        "partition/down/clear, or (distributed) kill/pause; see scenarios/ and swarm/faultplan.py")
    p.add_argument("--no-robot-sensing", dest="robot_sensing", action="store_false",
                   help="robots know each other only through the radio (the paper's model); by default the range "
                        "sensor also reports the other robots within Rs")
    p.add_argument("--sensor-fp", type=sensor_rate, default=0.0, metavar="R",
                   help="false-positive rate in [0, 1): a sensed free cell is reported as an obstacle (default 0)")
    p.add_argument("--sensor-fn", type=sensor_rate, default=0.0, metavar="R",
                   help="false-negative rate in [0, 1): a sensed obstacle cell is reported free (default 0)")
    try:
        from .launcher import add_distributed_args
    except ImportError:
        pass
    else:
        add_distributed_args(p)
    p.set_defaults(func=main, scenario_defaults={d: p.get_default(d) for d in SCENARIO_OPTIONS})


def _scenario(args: argparse.Namespace) -> Scenario:
    """The run's scenario: from ``--scenario FILE`` (options that would contradict it are
    refused) or from the options."""
    if args.scenario is None:
        return scenario_from_args(args)
    given = [d for d, default in args.scenario_defaults.items() if getattr(args, d) != default]
    if given:
        flags = ", ".join("--" + d.replace("_", "-") for d in given)
        raise UsageError(f"--scenario {args.scenario} fixes the scenario; drop {flags}")
    try:
        return Scenario.from_file(args.scenario)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def main(args: argparse.Namespace) -> int:
    sc = _scenario(args)
    if sc.faults is not None:  # a --scenario file's timeline meets this runtime here
        sc.faults.check(sc.n_agents, sc.preset.episode.max_steps, args.runtime)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a directory")
    if args.watch >= sc.n_agents:
        raise UsageError(f"--watch {args.watch} names no robot (robots are 0..{sc.n_agents - 1})")
    recorder = None
    if args.mcap is not None:
        from .mcap_record import EmbeddedRecorder, check_mcap_path

        check_mcap_path(args.mcap)
        if args.runtime == "embedded":
            recorder = EmbeddedRecorder(Path(args.mcap), sc, args.mcap_map_every)
    start = time.perf_counter()
    if args.runtime == "embedded":
        team, metrics = run_embedded(sc, frame_every_for(args.frame_every, sc), args.watch,
                                     on_tick=recorder.on_tick if recorder is not None else None)
        grid, curve, frames = team.grid, team.recorder.curve, team.frames
    else:
        from .launcher import run_distributed

        grid, metrics, curve, frames = run_distributed(sc, out, args, frame_every=frame_every_for(args.frame_every, sc))
    metrics["wall_s"] = round(time.perf_counter() - start, 3)
    metrics["runtime"] = args.runtime
    write_outputs(out, sc, grid, metrics, curve, frames, args.watch)
    if sc.faults is not None:
        from .faultplan import write_timeline

        write_timeline(out / "faults_timeline.jsonl", metrics.get("faults_timeline", []))
    if recorder is not None:
        recorder.close(out)
    if args.mcap is not None:
        print(f"MCAP recording: {args.mcap} ({Path(args.mcap).stat().st_size / 1024:.0f} KiB)")
    print(f"{args.runtime} run: {summary_line(metrics)} | wall {metrics['wall_s']:.1f} s -> {out}")
    return 0
