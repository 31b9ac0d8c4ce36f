"""``swarm collect``: write a distributed run's results from the files its nodes left.

    swarm collect --run-dir runs/d5                  # metrics.json, coverage.png, animation.gif
    swarm collect --run-dir /runs/compose --wait 30  # the compose file's collector service

``swarm run --runtime distributed`` does this itself when its processes have stopped; a run
without that launcher (``docker compose up``, nodes started by hand) has only ``DIR/nodes/``.
This command builds the same ``metrics.json``, ``scenario.json``, ``coverage.png`` and (when the
sim recorded frames, ``--frame-every``) ``animation.gif`` from them, with the same code
(:mod:`swarm.collect`).  ``--wait S``: the agents and the radio write their files a moment after
the sim: wait up to S seconds for them (a robot that never wrote any counts in ``missing_maps``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .args import nonneg_int

__all__ = ["register", "main"]


def _seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (v >= 0 and v != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a number of seconds >= 0, got {text!r}")
    return v


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("collect", help="write a distributed run's metrics, plots and animation from its node files",
                       description=__doc__)
    p.add_argument("--run-dir", required=True, metavar="DIR", help="the run directory (scenario.json, nodes/)")
    p.add_argument("--out", default=None, metavar="DIR", help="where to write the results (default: the run directory)")
    p.add_argument("--watch", type=nonneg_int, default=None, metavar="K",
                   help="robot whose four maps the animation shows (default: the one that recorded them)")
    p.add_argument("--wait", type=_seconds, default=0.0, metavar="S",
                   help="wait up to S seconds for node files still being written")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from .collect import CollectError, collect_run
    from .episode import summary_line
    from .errors import UsageError

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise UsageError(f"--run-dir {run_dir} is not a directory")
    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a directory")
    try:
        done = collect_run(run_dir, out, watch=args.watch, wait_s=args.wait)
    except CollectError as exc:
        raise UsageError(str(exc)) from None
    if done.missing:
        print(f"swarm collect: no results from {', '.join(n.removesuffix('.json') for n in done.missing)}",
              file=sys.stderr)
    print(f"collected run: {summary_line(done.metrics)} -> {done.out}")
    return 0
