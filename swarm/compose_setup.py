"""The compose file's ``setup`` service: the run files the launcher would write before its nodes.

``swarm compose ... --init-run-dir DIR [--init-broker-dir BDIR]`` runs this once per
``docker compose up``, before every other project service (they wait for it to complete):

* ``DIR/scenario.json`` and ``DIR/endpoints.json`` (run id, how to join: the router in client
  mode, the sim's and the radio's listeners in the secure peer mode, ``"secure"``);
* ``DIR/keys/robot-K.key`` (kept when all N are there: nodes of a run that goes on hold them),
  and with ``--secure`` the service secret and the zenoh usrpwd dictionary, as
  ``swarm run --secure`` makes them (:mod:`swarm.acl`);
* the broker's files and the telemetry's MQTT login (:mod:`swarm.broker`);
* the outputs of an earlier, *finished* run are removed (the nodes' files, the collected
  results), as the launcher removes them: a stale ``sim.ready`` would pass the sim's
  healthcheck at once, a stale checkpoint would be "resumed" by a restarted agent, and the
  collector would read the old results.  Files of a run that is still going (the sim wrote
  ``sim.ready`` but no ``sim.json`` yet) are left alone: a second ``docker compose up`` while
  it runs must not pull its files away; ``docker compose down -v`` starts from nothing.
"""

from __future__ import annotations

import json
from pathlib import Path

from .scenario import Scenario

__all__ = ["write_run_dir", "run_in_progress", "STALE_OUTPUTS"]

STALE_OUTPUTS = ("metrics.json", "coverage.png", "animation.gif", "faults.jsonl", "restarts.json")
"""Files of the run directory a finished run leaves besides ``nodes/`` (what ``swarm collect``
and the nodes write there)."""


def run_in_progress(run_dir: Path) -> bool:
    """Whether the sim of ``run_dir`` has started and not finished (``sim.ready``, no ``sim.json``)."""
    nodes = Path(run_dir) / "nodes"
    return (nodes / "sim.ready").is_file() and not (nodes / "sim.json").is_file()


def _clear_stale(run_dir: Path) -> None:
    nodes = run_dir / "nodes"
    if nodes.is_dir():
        for stale in nodes.iterdir():
            if stale.is_file() or stale.is_symlink():
                stale.unlink()
    for name in STALE_OUTPUTS:
        (run_dir / name).unlink(missing_ok=True)


def write_run_dir(run_dir: Path, sc: Scenario, run_id: str, *, connect: list[str] | None = None,
                  hub: str | None = None, radio_hub: str | None = None, secure: bool = False,
                  broker_dir: Path | None = None) -> bool:
    """Write what the nodes of a compose run read (see the module docstring); returns whether
    the outputs of an earlier run were cleared (False: a run is in progress there)."""
    from .keystore import key_path, write_keys

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    fresh = not run_in_progress(run_dir)
    if fresh:
        _clear_stale(run_dir)
    (run_dir / "nodes").mkdir(exist_ok=True)
    (run_dir / "scenario.json").write_text(json.dumps(sc.to_dict(), indent=2) + "\n")
    peer = hub is not None
    endpoints = {
        "run_id": run_id, "key_prefix": f"swarm/{run_id}/", "mode": "peer" if peer else "client",
        "hub": hub, "radio": radio_hub, "connect": [ep for ep in (hub, radio_hub) if ep] if peer else list(connect or []),
        "n_agents": sc.n_agents, "secure": bool(secure),
    }
    (run_dir / "endpoints.json").write_text(json.dumps(endpoints, indent=2) + "\n")
    keys = run_dir / "keys"
    if not all(key_path(keys, r).is_file() for r in range(sc.n_agents)):
        write_keys(keys, sc.n_agents, overwrite=True)
    if secure:
        from . import acl

        acl.ensure_service_secret(keys)
        acl.write_dictionary(keys, sc.n_agents)
    if broker_dir is not None:
        from .broker import write_broker_files

        write_broker_files(broker_dir, keys)
    return fresh
