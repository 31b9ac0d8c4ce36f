"""The timing defaults every node, the launcher and compose share (and the CLI shows in its help).

Kept free of heavy imports (no zenoh, no numpy) so that ``swarm --help`` and the compose
generator read them without loading the runtime.
"""

from __future__ import annotations

__all__ = ["DEFAULT_DEADLINE_S", "DEFAULT_SIM_GRACE_S", "HEARTBEAT_EVERY"]

DEFAULT_DEADLINE_S = 10.0
"""Per-tick deadline of lockstep mode (s): generous, a failsafe breaks bit-for-bit equality."""

DEFAULT_SIM_GRACE_S = 10.0
"""How long (s) the radio and the agents wait for a vanished sim to come back (``swarm sim
--resume``) before they stop with status ``sim_lost`` (0: at once).  A resumed sim may send
ticks a robot already did (its checkpoint is older than the kill): the robot then rewinds its
clock to the sim's tick and keeps its maps (what it sensed is true of the static world; see
docs/distributed.md)."""

HEARTBEAT_EVERY = 10
"""Ticks between MAVLink heartbeats, the sim's and each agent's (1 Hz at dt = 0.1 s)."""
