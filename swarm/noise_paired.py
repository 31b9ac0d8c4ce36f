"""Paired noise test: every trust ``beta`` fused on the same deliveries (``swarm eval noise --paired``).

The paper's protocol (Sec. 7.3) runs one episode per ``(beta, sigma)`` cell.  The final map
accuracy then mixes two effects: the fusion's (what ``beta`` is for) and the trajectory's (the
planner reads the fused maps, so a different ``beta`` sends the robots elsewhere, to cells
explored at other times and by other robots).  With one or a few episodes per cell the second
is larger than the first: on our small preset two cells differ by +-0.3 % from trajectory
alone, more than any ``beta`` changes.

Paired cells remove the trajectory term.  One episode per ``(sigma, seed)`` is driven by the
minds of the scenario's own ``beta`` (the preset's 0.8 unless ``--drive-beta``); beside them,
one *shadow* :class:`agents.mind.Minds` batch per ``beta`` reads exactly what the driving minds
read at every tick (the sensor patches and the radio's deliveries, noise draws included,
through :attr:`agents.team.EmbeddedTeam.on_inputs`) and fuses it with its own ``beta``.
Self maps do not depend on fusion, so every shadow's share messages would be the driving
ones: the deliveries are exactly what each shadow would have received.  All minds share one
codec instance, so each delivered latent is decoded once (:meth:`LatentCodec.decode_soft`
caches by payload bytes).  A shadow whose ``beta`` equals the driving one reproduces the
driving minds' maps bit for bit (tested).

Accuracy per shadow is the paper's formula on the collective (OR over robots) fused maps.

Where trust can matter.  With exact sensors the final map cannot depend on ``beta``
(``docs/noise_grid.md``: a robot re-fuses its self-explored cells from its own exact map at
every tick it hears nobody), so each shadow also reports its *contact accuracy*: the paper's
formula on one robot's own fused map, averaged over the robot-ticks at which that robot has at
least one real neighbour (Algorithm 2 chose a robot whose message was delivered), the moments
at which ``beta`` weighs the robot's own belief against its neighbours'.  The contact
robot-ticks are the same for every shadow (Algorithm 2 does not read fused maps).  With an
imperfect sensor (``sensor_fp`` / ``sensor_fn``) the robot's own belief is itself wrong at
times, which is the other condition under which trust can change the final map.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from agents import bitmaps
from agents.mind import Minds
from sim.metrics import map_accuracy

from .scenario import Scenario, build_grid, make_codec, make_controller

__all__ = ["run_paired_episode", "collective_accuracy", "robot_accuracy"]


def collective_accuracy(grid: np.ndarray, minds: Minds) -> float:
    """Paper Sec. 7.3 accuracy of the OR over robots of ``minds``' fused maps on ``grid`` (H, W)."""
    w = grid.shape[1]
    obs = bitmaps.unpack(np.bitwise_or.reduce(minds.fused_obs, axis=0), w)
    exp = bitmaps.unpack(np.bitwise_or.reduce(minds.fused_exp, axis=0), w)
    return map_accuracy(grid, obs, exp)


def robot_accuracy(truth: np.ndarray, fused_obs: np.ndarray, fused_exp: np.ndarray) -> np.ndarray:
    """Paper Sec. 7.3 accuracy of each robot's own fused map: (k,) float64 for packed maps
    ``fused_obs``/``fused_exp`` (k, H, Wq) against the packed ground truth ``truth`` (H, Wq);
    1.0 where nothing is explored (as :func:`sim.metrics.map_accuracy`)."""
    right = fused_exp & ~(fused_obs ^ truth[None])
    total = bitmaps.popcount(fused_exp, axis=(1, 2))
    return np.where(total > 0, bitmaps.popcount(right, axis=(1, 2)) / np.maximum(total, 1), 1.0)


def run_paired_episode(sc_dict: dict, betas: list[float]) -> dict:
    """One episode of the scenario ``sc_dict`` (:meth:`Scenario.to_dict`) with a shadow mind
    batch per trust value in ``betas``.  Returns the driving episode's metrics plus
    ``paired_accuracy`` ``{beta: final collective accuracy}``, ``contact_accuracy`` ``{beta:
    mean accuracy of a robot's fused map over its robot-ticks in contact}`` (None when no robot
    ever had a real neighbour), ``contact_robot_ticks`` and ``scenario``."""
    from agents.team import EmbeddedTeam

    sc = Scenario.from_dict(sc_dict)
    grid = build_grid(sc)
    codec = make_codec(sc)
    ids = np.arange(sc.n_agents, dtype=np.int64)
    shadows = {float(b): Minds(ids, sc.n_agents, grid.shape, replace(sc.preset.mind, trust=float(b)), codec)
               for b in betas}
    truth = bitmaps.pack(grid)
    contact_sum = dict.fromkeys(shadows, 0.0)
    contact_n = 0

    def feed(inputs) -> None:
        nonlocal contact_n
        rows = np.empty(0, dtype=np.int64)
        for beta, minds in shadows.items():
            minds.sense(inputs.patches)
            nbrs = minds.integrate(inputs.tick, inputs.pos, inputs.deliveries)
            rows = np.flatnonzero(nbrs.real.any(axis=1))
            if rows.size:
                contact_sum[beta] += float(robot_accuracy(truth, minds.fused_obs[rows], minds.fused_exp[rows]).sum())
        contact_n += int(rows.size)  # the same rows for every beta: Algorithm 2 reads no fused map

    team = EmbeddedTeam(grid, sc.preset, sc.n_agents, make_controller(sc), codec, seed=sc.seed, on_inputs=feed,
                        spawn=sc.spawn)
    metrics = team.run()
    metrics["paired_accuracy"] = {b: collective_accuracy(grid, m) for b, m in shadows.items()}
    metrics["contact_accuracy"] = {b: (contact_sum[b] / contact_n if contact_n else None) for b in shadows}
    metrics["contact_robot_ticks"] = contact_n
    metrics["drive_accuracy"] = collective_accuracy(grid, team.minds)
    metrics["curve"] = [round(float(c), 5) for c in team.recorder.curve]
    metrics["scenario"] = sc_dict
    return metrics
