"""What one agent process costs per lockstep tick, and why: the same robot's work measured
offline (one process, nothing else running) and inside a distributed run of N agents, plus
the floor that the transport alone puts on a tick.

    python bench/agent_floor.py                      # N = 20, small preset, random planner, 200 ticks
    python bench/agent_floor.py --agents 10 --ticks 300 --json runs/agent-floor.json

1. A distributed lockstep run (``bench/middleware.py``'s scenario) with ``--record``: every
   agent writes its inputs (raw sensor frame and radio bundles) per tick.  From the nodes'
   own counters: each role's CPU ms per tick after start-up (agents: mean).
2. Offline, in this process, the recorded inputs of a few robots replayed through the same
   code an agent node runs per tick, phase by phase (CPU time): decode the sensor frame,
   decode the bundles, ``AgentCore.step`` (the mind and the controller), encode the share
   message and the signed MAVLink setpoint, and a checkpoint every 10 ticks.
3. The transport floor: a responder process that receives three messages per cycle and
   publishes two (an agent's pattern: sensor frame and bundle in, share message and setpoint
   out, plus one spare) over loopback zenoh, once through the nodes' asyncio bridge
   (:class:`swarm.nodes.common.MergedInbox`) and once through a blocking thread queue; CPU
   microseconds per cycle of the responder.

The gap between (1)'s agent CPU and (2)'s sum is what running N + 2 processes on a few cores
adds (cache and TLB refills after every switch, the event loop, zenoh's thread); (3) is the
part of it that the transport pays even on an idle machine.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

_IN_KEYS = ("floor/sensor", "floor/rx", "floor/spare")
_OUT_KEYS = ("floor/tx", "floor/up")
_IN_SIZES = (2500, 8000, 60)
_OUT_SIZES = (500, 50)


# ---------------------------------------------------------------------------------- transport
def _responder(endpoint: str, mode: str, rounds: int, warmup: int) -> None:
    """The agent-like side of the transport floor (a separate process): prints its CPU us per cycle."""
    import asyncio

    import zenoh

    from swarm.nodes.common import MergedInbox
    from swarm.transport import Bridge, TransportSettings, direct_callback, open_session

    def report(c0: float) -> None:
        print(json.dumps({"cpu_us_per_cycle": 1e6 * (time.process_time() - c0) / (rounds - warmup)}), flush=True)

    with open_session(TransportSettings(connect=(endpoint,))) as session:
        if mode == "asyncio":
            async def main() -> None:
                bridge = Bridge(session, asyncio.get_running_loop(), express=False)
                inbox = MergedInbox(bridge, "floor")
                for key in _IN_KEYS:
                    inbox.add(key)
                bridge.declare_alive("floor/alive")
                got: set[str] = set()
                c0, n = 0.0, 0
                while n < rounds:
                    got.add((await inbox.get()).key)
                    if len(got) == len(_IN_KEYS):
                        got.clear()
                        for key, size in zip(_OUT_KEYS, _OUT_SIZES):
                            bridge.put(key, bytes(size))
                        n += 1
                        if n == warmup:
                            c0 = time.process_time()
                report(c0)
                await asyncio.sleep(0.5)

            asyncio.run(main())
            return
        q: queue.SimpleQueue = queue.SimpleQueue()
        subs = [session.declare_subscriber(k, direct_callback(lambda s: q.put(str(s.key_expr)))) for k in _IN_KEYS]
        pubs = [session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK, express=False)
                for k in _OUT_KEYS]
        token = session.liveliness().declare_token("floor/alive")
        got = set()
        c0, n = 0.0, 0
        while n < rounds:
            got.add(q.get())
            if len(got) == len(_IN_KEYS):
                got.clear()
                for pub, size in zip(pubs, _OUT_SIZES):
                    pub.put(bytes(size))
                n += 1
                if n == warmup:
                    c0 = time.process_time()
        report(c0)
        time.sleep(0.5)
        del subs, token


def transport_floor(mode: str, rounds: int = 3000, warmup: int = 300) -> float:
    """CPU us per cycle of the responder (``mode``: ``asyncio`` or ``queue``)."""
    import zenoh

    from swarm.transport import TransportSettings, direct_callback, free_tcp_port, open_session, tcp_endpoint

    ep = tcp_endpoint(free_tcp_port())
    with open_session(TransportSettings(listen=(ep,))) as session:
        proc = subprocess.Popen([sys.executable, __file__, "--responder", ep, mode, str(rounds), str(warmup)],
                                stdout=subprocess.PIPE, text=True, start_new_session=True)
        try:
            back: queue.SimpleQueue = queue.SimpleQueue()
            subs = [session.declare_subscriber(k, direct_callback(lambda s: back.put(1))) for k in _OUT_KEYS]
            pubs = [session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK, express=False)
                    for k in _IN_KEYS]
            end = time.monotonic() + 30
            while not list(session.liveliness().get("floor/alive", timeout=1.0)):
                if time.monotonic() > end:
                    raise RuntimeError("the responder did not come up")
            while not all(p.matching_status.matching for p in pubs):
                time.sleep(0.01)
            time.sleep(0.3)  # the responder's publishers to become known here
            payloads = [bytes(n) for n in _IN_SIZES]
            for _ in range(rounds):
                for pub, payload in zip(pubs, payloads):
                    pub.put(payload)
                for _ in _OUT_KEYS:
                    back.get(timeout=10)
            out, _ = proc.communicate(timeout=30)
            del subs
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return float(json.loads(out.strip().splitlines()[-1])["cpu_us_per_cycle"])


# ---------------------------------------------------------------------------------- offline
def offline_phases(rec: Path, checkpoint_dir: Path) -> dict[str, float]:
    """CPU ms per tick of each phase of one agent's tick, replaying its recording ``rec``."""
    from swarm.mavlink import MavlinkEncoder
    from swarm.nodes.agent_checkpoint import Checkpoint, write_checkpoint
    from swarm.nodes.agent_core import AgentCore
    from swarm.nodes.agent_replay import read_recording
    from swarm.scenario import Scenario
    from swarm.wire.sensor import decode_sensor
    from swarm.wire.share import decode_bundle, encode_share

    header, records = read_recording(rec)
    robot = int(header["robot"])
    core = AgentCore(Scenario.from_dict(header["scenario"]), robot)
    core.warm_up()
    encoder = MavlinkEncoder(robot, "robot", key=bytes(32))
    phases = dict.fromkeys(("decode sensor", "decode bundles", "step (mind + controller)", "encode share + setpoint",
                            "checkpoint (every 10)"), 0.0)
    clock = time.process_time
    ticks: list[int] = []
    for rec_tick in records:
        c0 = clock()
        frame = decode_sensor(rec_tick["sensor"], expect_id=robot, window=core.window, expect_robots=core.robot_sensing)
        c1 = clock()
        msgs = [m for raw in rec_tick["rx"] for m in decode_bundle(raw, expect_id=robot).messages]
        c2 = clock()
        out = core.step(frame, msgs)
        c3 = clock()
        encode_share(out.share)
        encoder.setpoint(out.tick, out.sent.tolist())
        c4 = clock()
        ticks.append(out.tick)
        if out.tick % 10 == 0:
            n = len(ticks)
            write_checkpoint(checkpoint_dir / f"agent-{robot}.ckpt", Checkpoint(
                run_id="bench", robot=robot, tick=out.tick, state=core.state_dict(), counters={},
                history={"ticks": np.asarray(ticks, np.int64), "targets": np.zeros((n, 2)), "sent": np.zeros((n, 2))}))
        c5 = clock()
        for name, dt in zip(phases, (c1 - c0, c2 - c1, c3 - c2, c4 - c3, c5 - c4)):
            phases[name] += dt
    return {k: 1000 * v / max(1, len(ticks)) for k, v in phases.items()}


# ---------------------------------------------------------------------------------- main
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=20)
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--replay", type=int, default=3, help="robots whose recordings are replayed offline")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", default=None, help="also write the figures here")
    ap.add_argument("--responder", nargs=4, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.responder:
        ep, mode, rounds, warmup = args.responder
        _responder(ep, mode, int(rounds), int(warmup))
        return
    if args.agents < 1 or args.ticks < 20 or args.replay < 1:
        ap.error("--agents >= 1, --ticks >= 20 and --replay >= 1")

    from tqdm import tqdm

    from sim.config import get_preset
    from swarm.launcher import distributed_options, run_distributed
    from swarm.scenario import Scenario

    preset = get_preset(args.preset).with_overrides(episode={"max_steps": args.ticks})
    sc = Scenario(preset=preset, difficulty=0.3, seed=args.seed, n_agents=args.agents, planner="random")
    results: dict = {"preset": args.preset, "agents": args.agents, "ticks": args.ticks, "cores": os.cpu_count(),
                     "load_average_1min": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory(prefix="bench-floor-") as tmp:
        out = Path(tmp) / "run"
        print(f"distributed run: N = {args.agents}, preset {args.preset}, {args.ticks} ticks, recording ...", flush=True)
        _, metrics, _, _ = run_distributed(sc, out, distributed_options(run_timeout=900, record=True))
        steps = int(metrics["steps"])

        def per_tick(name: str) -> float:
            d = json.loads((out / "nodes" / f"{name}.json").read_text())
            return 1000 * (float(d["cpu_s"]) - float(d.get("cpu_startup_s") or 0.0)) / max(1, steps)

        agents = [per_tick(f"agent-{r}") for r in range(args.agents)]
        results["in_run_cpu_ms_per_tick"] = {"agent_mean": float(np.mean(agents)), "sim": per_tick("sim"),
                                             "radio": per_tick("radio")}
        robots = np.linspace(0, args.agents - 1, min(args.replay, args.agents)).round().astype(int).tolist()
        offline = [offline_phases(out / "nodes" / f"agent-{r}.rec", Path(tmp))
                   for r in tqdm(robots, desc="offline replay", unit="robot")]
    results["offline_robots"] = robots
    results["offline_ms_per_tick"] = {k: float(np.mean([o[k] for o in offline])) for k in offline[0]}
    floors = {}
    for mode in tqdm(("asyncio", "queue"), desc="transport floor", unit="mode"):
        floors[mode] = transport_floor(mode)
    results["transport_floor_cpu_us_per_cycle"] = floors

    run = results["in_run_cpu_ms_per_tick"]
    off = results["offline_ms_per_tick"]
    total_off = sum(off.values())
    print(f"\nin the run (CPU ms per tick after start-up): agent mean {run['agent_mean']:.2f}, sim {run['sim']:.2f}, "
          f"radio {run['radio']:.2f}; load average {results['load_average_1min']:.1f} at the start")
    print(f"offline, the same inputs (robots {robots}), CPU ms per tick:")
    for k, v in off.items():
        print(f"  {k:<28} {v:6.3f}")
    print(f"  {'sum':<28} {total_off:6.3f}   ({run['agent_mean'] / total_off:.1f}x of it in the run)")
    print(f"transport floor (3 messages in, 2 out per cycle, idle peer): asyncio bridge "
          f"{floors['asyncio']:.0f} us, blocking queue {floors['queue']:.0f} us of CPU per cycle")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
