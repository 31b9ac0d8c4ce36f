"""Middleware speed: lockstep ticks per second of the distributed runtime for N agent processes
with the cheapest controller (``--planner random``), against the embedded runtime on the same
scenario and a raw zenoh ping-pong between two processes, all measured in the same run; and
the bytes per tick on the wire.

    python bench/middleware.py                       # N = 1, 5, 10, 20, 300 ticks after 50 warm-up
    python bench/middleware.py --agents 20 --ticks 500 --json runs/bench-middleware.json

Figures: embedded ticks/s (one process, batched), distributed ticks/s (the sim's wall time per
lockstep tick, after warm-up; process start-up excluded), their ratio (goal for N = 20: >= 0.5),
wire bytes per tick (every payload every node published: sensor frames, MAVLink, share
messages, radio bundles, world, progress) and the share-message bytes per tick (the radio's
``payload_bytes``, what the embedded metrics count), and the CPU milliseconds per tick of the
embedded run and of every distributed role (agent mean, sim, radio, total), with the floor
that the total puts on a tick on this machine's cores.  The ping-pong is one zenoh peer echoing
another over loopback (the floor of one lockstep hop: a tick needs two).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def pong(endpoint: str) -> None:
    """The echo side of the ping-pong (a separate process)."""
    import zenoh

    from swarm.transport import TransportSettings, open_session

    with open_session(TransportSettings(connect=(endpoint,))) as session:
        pub = session.declare_publisher("bench/pong", congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        keep = [session.declare_subscriber("bench/ping", lambda s: pub.put(s.payload)),
                session.liveliness().declare_token("bench/alive/pong")]
        while keep:
            time.sleep(1.0)


def ping_pong(rounds: int = 2000, sizes=(64, 8192)) -> dict:
    """Round-trip times (us) between this process and a pong process, raw zenoh (no asyncio)."""
    import queue

    import zenoh

    from swarm.transport import TransportSettings, free_tcp_port, open_session, tcp_endpoint

    ep = tcp_endpoint(free_tcp_port())
    out = {}
    with open_session(TransportSettings(listen=(ep,))) as session:
        proc = subprocess.Popen([sys.executable, __file__, "--pong", ep], start_new_session=True)
        try:
            got: queue.SimpleQueue[bytes] = queue.SimpleQueue()
            sub = session.declare_subscriber("bench/pong", lambda s: got.put(s.payload.to_bytes()))  # noqa: F841
            pub = session.declare_publisher("bench/ping", congestion_control=zenoh.CongestionControl.BLOCK, express=True)
            end = time.monotonic() + 30
            while not list(session.liveliness().get("bench/alive/pong", timeout=1.0)):
                if time.monotonic() > end:
                    raise RuntimeError("the pong process did not come up")
            while not pub.matching_status.matching:
                time.sleep(0.01)
            for size in sizes:
                payload = bytes(size)
                for _ in range(100):  # warm-up (and the pong's subscriber to become known)
                    pub.put(payload)
                    got.get(timeout=10)
                rtt = []
                for _ in range(rounds):
                    t0 = time.perf_counter()
                    pub.put(payload)
                    got.get(timeout=10)
                    rtt.append(time.perf_counter() - t0)
                a = np.asarray(rtt) * 1e6
                out[size] = {"median_us": float(np.median(a)), "p90_us": float(np.percentile(a, 90))}
        finally:
            proc.kill()
            proc.wait()
    return out


def embedded_rate(sc, ticks: int, warmup: int) -> tuple[float, float]:
    """(ticks per second of wall time, CPU ms per tick) of the embedded runtime."""
    from agents.team import EmbeddedTeam
    from swarm.scenario import build_grid, make_codec, make_controller

    team = EmbeddedTeam(build_grid(sc), sc.preset, sc.n_agents, make_controller(sc), make_codec(sc), seed=sc.seed)
    for _ in range(warmup):
        team.step()
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(ticks):
        team.step()
    return ticks / (time.perf_counter() - t0), 1000 * (time.process_time() - c0) / ticks


def node_cpu(out: Path, steps: int) -> dict:
    """CPU ms per tick after start-up of each role (agents: mean and sum over the N processes),
    from the nodes' own ``cpu_s`` / ``cpu_startup_s`` (user + system, every thread)."""
    def per_tick(path: Path) -> float:
        d = json.loads(path.read_text())
        return 1000 * (float(d["cpu_s"]) - float(d.get("cpu_startup_s") or 0.0)) / max(1, steps)

    nodes = out / "nodes"
    agents = [per_tick(p) for p in sorted(nodes.glob("agent-*.json"))]
    sim, radio = per_tick(nodes / "sim.json"), per_tick(nodes / "radio.json")
    return {"agent_mean": float(np.mean(agents)) if agents else 0.0, "agents_total": float(np.sum(agents)),
            "sim": sim, "radio": radio, "total": float(np.sum(agents)) + sim + radio}


def distributed_rate(sc, ticks: int, warmup: int, workdir: Path) -> dict:
    from swarm.launcher import distributed_options, run_distributed

    out = workdir / f"n{sc.n_agents}"
    t0 = time.perf_counter()
    _, metrics, _, _ = run_distributed(sc, out, distributed_options(run_timeout=600))
    total = time.perf_counter() - t0
    sim = np.load(out / "nodes" / "sim.npz")
    wall = sim["tick_wall"][warmup:]
    steps = int(metrics["steps"])
    d = metrics["distributed"]
    return {
        "ticks_per_s": float(len(wall) / wall.sum()), "tick_ms_median": float(np.median(wall) * 1000),
        "wire_bytes_per_tick": d["wire_bytes_out"] / steps, "share_bytes_per_tick": metrics["bytes_sent"] / steps,
        "failsafe": d["failsafe"], "wall_s_total": total, "steps": steps,
        "cpu_ms_per_tick": node_cpu(out, steps),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", default="1,5,10,20")
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--difficulty", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", default=None, help="also write the figures here")
    ap.add_argument("--keep", default=None, metavar="DIR", help="keep the run directories (logs) here")
    ap.add_argument("--pong", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.pong:
        pong(args.pong)
        return

    from sim.config import get_preset
    from swarm.scenario import Scenario

    preset = get_preset(args.preset).with_overrides(episode={"max_steps": args.warmup + args.ticks})
    results = {"preset": args.preset, "planner": "random", "ticks": args.ticks, "warmup": args.warmup, "runs": []}
    pp = ping_pong()
    results["ping_pong"] = pp
    print(f"raw zenoh ping-pong (2 processes, loopback): 64 B {pp[64]['median_us']:.0f} us median RTT "
          f"(p90 {pp[64]['p90_us']:.0f}), 8 KiB {pp[8192]['median_us']:.0f} us")
    print(f"preset {args.preset}, planner random, lockstep, {args.ticks} ticks after {args.warmup} warm-up")
    print(f"{'N':>3} {'embedded t/s':>13} {'distributed t/s':>16} {'ratio':>6} {'tick ms':>8} "
          f"{'wire B/tick':>12} {'share B/tick':>13} {'failsafe':>9} {'CPU ms/tick: emb':>17} {'dist':>6} "
          f"{'agent':>6} {'sim':>5} {'radio':>6}")
    with tempfile.TemporaryDirectory(prefix="bench-mw-") as tmp:
        tmp = args.keep or tmp
        for n in [int(x) for x in args.agents.split(",")]:
            sc = Scenario(preset=preset, difficulty=args.difficulty, seed=args.seed, n_agents=n, planner="random")
            # embedded before and after (the faster counts: the ratio is never flattered by a
            # slow moment of a shared machine)
            emb1, emb_cpu = embedded_rate(sc, args.ticks, args.warmup)
            dist = distributed_rate(sc, args.ticks, args.warmup, Path(tmp))
            emb2, emb_cpu2 = embedded_rate(sc, args.ticks, args.warmup)
            emb, emb_cpu = max(emb1, emb2), min(emb_cpu, emb_cpu2)
            ratio = dist["ticks_per_s"] / emb
            cpu = dist["cpu_ms_per_tick"]
            results["runs"].append({"n": n, "embedded_ticks_per_s": emb, "embedded_runs_ticks_per_s": [emb1, emb2],
                                    "embedded_cpu_ms_per_tick": emb_cpu, **dist, "ratio": ratio})
            print(f"{n:>3} {emb:>13.1f} {dist['ticks_per_s']:>16.1f} {ratio:>6.2f} {dist['tick_ms_median']:>8.1f} "
                  f"{dist['wire_bytes_per_tick']:>12.0f} {dist['share_bytes_per_tick']:>13.0f} {dist['failsafe']:>9} "
                  f"{emb_cpu:>17.2f} {cpu['total']:>6.1f} {cpu['agent_mean']:>6.2f} {cpu['sim']:>5.2f} {cpu['radio']:>6.2f}",
                  flush=True)
    cores = os.cpu_count() or 1
    last = results["runs"][-1] if results["runs"] else None
    if last:
        floor = last["cpu_ms_per_tick"]["total"] / cores
        print(f"N={last['n']}: the distributed nodes burn {last['cpu_ms_per_tick']['total']:.1f} CPU ms per tick, so on "
              f"{cores} cores a tick cannot take less than {floor:.1f} ms ({1000 / floor:.0f} ticks/s at most; "
              f"half the embedded rate needs <= {2000 / last['embedded_ticks_per_s']:.1f} ms)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
