"""The robots' minds: the four maps each robot keeps, built only from its own sensing and
from what the radio delivered (paper Sec. 2 and 5), batched over ``n`` robots.

The same class serves both runtimes: the embedded team loop holds one ``Minds`` for all N
robots; an agent process holds one for its single robot.  Every per-robot computation is
independent of the others in the batch, so both give bit-identical maps.

Per tick, in this order (docs/design.md "One clock"):
1. :meth:`Minds.sense`      - own sensor patch -> self maps (O_s, E_s);
2. :meth:`Minds.integrate`  - this tick's deliveries -> Algorithm 2 -> decode -> fusion;
3. :meth:`Minds.view`       - what the controller may look at (with the robots the range
   sensor saw this tick: they steer avoidance, never the fusion, which needs maps);
4. :meth:`Minds.share`      - the outgoing share message (self maps only, encoded).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Sequence

import numpy as np

from sim.config import MindConfig

from . import bitmaps
from .codec import DecodeCache
from .fusion import fuse_packed, fuse_soft
from .neighbours import choose_neighbours, virtual_neighbours
from .types import MapCodec, MindView, NeighbourSet, PeerMemory, SensedRobots, SensorPatches, ShareMessage

__all__ = ["Minds"]

log = logging.getLogger(__name__)


class Minds:
    """Maps and radio memory of ``n`` robots.

    ``self_obs``/``self_exp``/``fused_obs``/``fused_exp``: (n, H, Wq) uint64 packed maps.
    ``peers``: what each robot last heard from each of the ``team_size`` robots.
    ``rejected``: count of delivered messages dropped, per reason.
    """

    def __init__(
        self,
        ids: Sequence[int] | np.ndarray,
        team_size: int,
        shape: tuple[int, int],
        cfg: MindConfig,
        codec: MapCodec,
        comm_range: float | None = None,
    ) -> None:
        self.ids = np.asarray(ids, dtype=np.int64)
        if self.ids.ndim != 1 or self.ids.size == 0:
            raise ValueError("a Minds batch needs at least one robot id")
        if np.any(self.ids < 0) or np.any(self.ids >= team_size):
            raise ValueError(f"robot ids {self.ids.tolist()} outside 0..{team_size - 1}")
        self.team_size = int(team_size)
        self.shape = (int(shape[0]), int(shape[1]))
        self.cfg = cfg
        self.codec = codec
        self.comm_range = comm_range
        n, (h, w) = self.ids.size, self.shape
        wq = bitmaps.words_per_row(w)
        self.self_obs = np.zeros((n, h, wq), dtype=np.uint64)
        self.self_exp = np.zeros_like(self.self_obs)
        self.fused_obs = np.zeros_like(self.self_obs)
        self.fused_exp = np.zeros_like(self.self_obs)
        self.peers = PeerMemory.empty(n, self.team_size)
        self.rejected: Counter[str] = Counter()
        self._cache = DecodeCache(codec, self.shape)
        self.soft = bool(getattr(cfg, "soft_fusion", False)) and self._cache.soft
        """Neighbours' obstacle maps enter the fusion as probabilities (:func:`fuse_soft`)."""
        self._row = {int(r): i for i, r in enumerate(self.ids)}
        self.sensed: SensedRobots | None = None
        """The robots the range sensors saw at the last :meth:`sense` (None: robot sensing off)."""

    @property
    def n(self) -> int:
        return int(self.ids.size)

    # ------------------------------------------------------------------ sensing
    def sense(self, patches: SensorPatches) -> None:
        """Write each robot's sensed window into its self maps (O_s, E_s) and keep the robots
        its sensor sees (``patches.robots``) for this tick's :meth:`view`."""
        self.sensed = patches.robots
        bitmaps.write_patches(self.self_obs, self.self_exp, self.shape[1], patches.origin, patches.sensed,
                              patches.obstacles)

    # ------------------------------------------------------------------ radio in
    def _reject(self, kind: str, detail: str) -> None:
        if self.rejected[kind] == 0:
            log.warning("dropping share message (%s): %s", kind, detail)
        self.rejected[kind] += 1

    def _usable(self, row: int, msg: ShareMessage) -> bool:
        if not (0 <= msg.sender < self.team_size):
            self._reject("bad_sender", f"sender {msg.sender} outside 0..{self.team_size - 1}")
            return False
        if msg.sender == self.ids[row]:
            self._reject("own_message", f"robot {msg.sender} heard itself")
            return False
        if msg.codec != self.codec.name:
            self._reject("wrong_codec", f"codec {msg.codec!r}, expected {self.codec.name!r}")
            return False
        for name in ("position", "velocity", "target"):
            v = getattr(msg, name)
            if type(v) is np.ndarray and v.shape == (2,) and v.dtype == np.float64:
                # what the wire decoders give: two float checks, no numpy call per message
                if math.isfinite(v[0]) and math.isfinite(v[1]):
                    continue
                self._reject("bad_state", f"{name} of robot {msg.sender} is not 2 finite numbers")
                return False
            v = np.asarray(v)
            if v.shape != (2,) or not np.all(np.isfinite(v)):
                self._reject("bad_state", f"{name} of robot {msg.sender} is not 2 finite numbers")
                return False
        return True

    def _decode_pairs(self, msgs: list[ShareMessage]) -> tuple[np.ndarray, np.ndarray]:
        """(obstacles, explored) of ``msgs``: packed, or float probabilities (obstacles, soft)."""
        if self.soft:
            return self._cache.decode_soft([m.obstacles for m in msgs]), self._cache.decode([m.explored for m in msgs])
        maps = self._cache.decode([m.obstacles for m in msgs] + [m.explored for m in msgs])
        return maps[: len(msgs)], maps[len(msgs):]

    def _decode(self, msgs: list[ShareMessage]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Decode both self maps of ``msgs``; ok (k,) marks the ones that decoded."""
        k = len(msgs)
        try:
            obs, exp = self._decode_pairs(msgs)
            return obs, exp, np.ones(k, dtype=bool)
        except ValueError:
            pass
        h, w = self.shape
        obs = np.zeros((k, h, w), np.float32) if self.soft else np.zeros((k, h, bitmaps.words_per_row(w)), np.uint64)
        exp = np.zeros((k, h, bitmaps.words_per_row(w)), dtype=np.uint64)
        ok = np.zeros(k, dtype=bool)
        for j, m in enumerate(msgs):
            try:
                o, e = self._decode_pairs([m])
            except ValueError as exc:
                self._reject("bad_payload", f"robot {m.sender}: {exc}")
                continue
            obs[j], exp[j], ok[j] = o[0], e[0], True
        return obs, exp, ok

    def integrate(self, tick: int, pos: np.ndarray, deliveries: Sequence[Sequence[ShareMessage]]) -> NeighbourSet:
        """Algorithm 2 over this tick's deliveries, then the fusion of Sec. 5.

        ``pos``: (n, 2) own positions; ``deliveries[i]``: messages delivered to batch row i
        at this tick (any order: they are sorted by sender id).  Returns the neighbour set.
        """
        n, m_max = self.n, self.cfg.max_neighbours
        self._cache.clear()
        # One message per sender: a duplicate (radio retransmission) keeps the newest tick (the
        # last delivered among equal ticks); one stable sort by (sender, tick) orders them so.
        usable = []
        for i in range(n):
            latest = {m.sender: m for m in sorted((m for m in deliveries[i] if self._usable(i, m)),
                                                  key=lambda m: (m.sender, m.tick))}
            usable.append(list(latest.values()))
        # Choose, decode the chosen; a neighbour whose maps do not decode is dropped and the
        # choice is made again without it (decoding only the chosen keeps latents cheap).
        while True:
            cands = self._candidates(usable)
            nbrs = self._choose(pos, cands)
            chosen = []
            for i in np.flatnonzero((nbrs.ids >= 0).any(axis=1)).tolist():
                by_sender = {m.sender: m for m in usable[i]}
                chosen += [(i, j, by_sender[int(s)]) for j, s in enumerate(nbrs.ids[i].tolist()) if s >= 0]
            obs, exp, ok = self._decode([c[2] for c in chosen]) if chosen else (np.empty(0), np.empty(0), np.ones(0, bool))
            if ok.all():
                break
            bad = {id(c[2]) for c, good in zip(chosen, ok) if not good}
            usable = [[m for m in row if id(m) not in bad] for row in usable]
        rows, _, senders, ticks, state = cands
        if senders.size:
            # (row, sender) pairs are distinct, so one fancy-indexed update per array is exact
            peers = self.peers
            newer = ticks >= peers.last_tick[rows, senders]
            rows, senders, ticks, state = rows[newer], senders[newer], ticks[newer], state[newer]
            peers.last_tick[rows, senders] = ticks
            peers.position[rows, senders] = state[:, 0]
            peers.velocity[rows, senders] = state[:, 1]
            peers.target[rows, senders] = state[:, 2]
        (h, w), wq = self.shape, self.self_obs.shape[-1]
        soft = self.soft and bool(chosen)  # nobody heard: the packed program, no float maps
        nbr_exp = np.zeros((n, m_max, h, wq), dtype=np.uint64)
        nbr_obs = np.zeros((n, m_max, h, w), np.float32) if soft else np.zeros_like(nbr_exp)
        if chosen:
            ii = np.fromiter((c[0] for c in chosen), np.int64, len(chosen))
            jj = np.fromiter((c[1] for c in chosen), np.int64, len(chosen))
            nbr_obs[ii, jj], nbr_exp[ii, jj] = obs, exp
        fuse = fuse_soft if soft else fuse_packed
        self.fused_obs, self.fused_exp = fuse(
            self.self_obs, self.self_exp, self.fused_obs, self.fused_exp, nbr_obs, nbr_exp, nbrs.real, self.cfg.trust
        )
        return nbrs

    @staticmethod
    def _candidates(usable: list[list[ShareMessage]]) -> tuple[np.ndarray, ...]:
        """The usable messages of every batch row, flat: (row, slot, sender, tick) (k,) int64
        each and the reported state (k, 3, 2) float64 (position, velocity, target)."""
        flat = [m for row in usable for m in row]
        k = len(flat)
        rows = np.repeat(np.arange(len(usable)), [len(row) for row in usable])
        slots = np.fromiter((j for row in usable for j in range(len(row))), np.int64, k)
        senders = np.fromiter((m.sender for m in flat), np.int64, k)
        ticks = np.fromiter((m.tick for m in flat), np.int64, k)
        state = np.array([(m.position, m.velocity, m.target) for m in flat], dtype=np.float64).reshape(k, 3, 2)
        return rows, slots, senders, ticks, state

    def _choose(self, pos: np.ndarray, cands: tuple[np.ndarray, ...]) -> NeighbourSet:
        """Algorithm 2 over the usable messages of each batch row (:meth:`_candidates`)."""
        rows, slots, senders, _, state = cands
        if senders.size == 0:
            return virtual_neighbours(pos, self.cfg.max_neighbours, self.shape)
        n, k = self.n, int(slots.max()) + 1
        cand_ids = np.full((n, k), -1, dtype=np.int64)
        cand = np.zeros((n, k, 3, 2))  # position, velocity, target
        cand_ids[rows, slots] = senders
        cand[rows, slots] = state
        return choose_neighbours(
            np.asarray(pos, dtype=np.float64), self.ids, cand_ids, cand[:, :, 0], cand[:, :, 1], cand[:, :, 2],
            self.cfg.max_neighbours, self.shape, self.comm_range,
        )

    # ------------------------------------------------------------------ out
    def view(self, tick: int, pos: np.ndarray, vel: np.ndarray, neighbours: NeighbourSet) -> MindView:
        """What the controllers may see at this tick (no ground truth in it)."""
        return MindView(
            tick=int(tick), ids=self.ids, pos=np.asarray(pos, dtype=np.float64), vel=np.asarray(vel, dtype=np.float64),
            shape=self.shape, fused_obs=self.fused_obs, fused_exp=self.fused_exp, self_obs=self.self_obs,
            self_exp=self.self_exp, neighbours=neighbours, peers=self.peers, sensed=self.sensed,
        )

    def share(self, tick: int, pos: np.ndarray, vel: np.ndarray, targets: np.ndarray,
              encode: np.ndarray | None = None) -> list[ShareMessage]:
        """One share message per robot: id, tick, state, target and the encoded self maps.

        ``encode`` (n,) bool, optional: only these rows are encoded; the others carry
        ``None`` payloads (the embedded runtime skips encoding for robots nobody can hear,
        which saves an autoencoder pass per robot and tick and changes no delivery).
        """
        n = self.n
        rows = np.arange(n) if encode is None else np.flatnonzero(np.asarray(encode, dtype=bool))
        obs: list = [None] * n
        exp: list = [None] * n
        if rows.size:
            payloads = self.codec.encode(np.concatenate([self.self_obs[rows], self.self_exp[rows]]), self.shape)
            for j, i in enumerate(rows):
                obs[i], exp[i] = payloads[j], payloads[rows.size + j]
        return [
            ShareMessage(
                sender=int(self.ids[i]), tick=int(tick),
                position=np.array(pos[i], dtype=np.float64), velocity=np.array(vel[i], dtype=np.float64),
                target=np.array(targets[i], dtype=np.float64),
                obstacles=obs[i], explored=exp[i], codec=self.codec.name,
            )
            for i in range(n)
        ]

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, np.ndarray]:
        """Copies of every array the minds hold (for checkpoints and equivalence tests)."""
        return {
            "ids": self.ids.copy(), "self_obs": self.self_obs.copy(), "self_exp": self.self_exp.copy(),
            "fused_obs": self.fused_obs.copy(), "fused_exp": self.fused_exp.copy(),
            "peer_last_tick": self.peers.last_tick.copy(), "peer_position": self.peers.position.copy(),
            "peer_velocity": self.peers.velocity.copy(), "peer_target": self.peers.target.copy(),
        }

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore what :meth:`state_dict` returned (a checkpoint): every array is checked
        first (present, shape of this batch, dtype), then all are copied in, so a rejected
        state leaves these minds exactly as they were.  Raises ValueError (one line)."""
        n, (h, wq) = self.n, self.self_obs.shape[1:]
        r = self.team_size
        want = {
            "ids": ((n,), np.int64), "self_obs": ((n, h, wq), np.uint64), "self_exp": ((n, h, wq), np.uint64),
            "fused_obs": ((n, h, wq), np.uint64), "fused_exp": ((n, h, wq), np.uint64),
            "peer_last_tick": ((n, r), np.int64), "peer_position": ((n, r, 2), np.float64),
            "peer_velocity": ((n, r, 2), np.float64), "peer_target": ((n, r, 2), np.float64),
        }
        missing = [name for name in want if name not in state]
        if missing:
            raise ValueError(f"checkpoint lacks {', '.join(missing)}")
        arrays = {name: np.asarray(state[name]) for name in want}
        for name, (shape, dtype) in want.items():
            a = arrays[name]
            if a.shape != shape:
                raise ValueError(f"checkpoint {name} has shape {a.shape}, expected {shape}")
            if a.dtype != np.dtype(dtype):
                raise ValueError(f"checkpoint {name} has dtype {a.dtype}, expected {np.dtype(dtype)}")
        if not np.array_equal(arrays["ids"], self.ids):
            raise ValueError(f"checkpoint is for robots {arrays['ids'].tolist()}, not {self.ids.tolist()}")
        for name in ("peer_position", "peer_velocity", "peer_target"):
            if not np.isfinite(arrays[name]).all():
                raise ValueError(f"checkpoint {name} holds non-finite values")
        for name in ("self_obs", "self_exp", "fused_obs", "fused_exp"):
            setattr(self, name, arrays[name].copy())
        self.peers = PeerMemory(
            last_tick=arrays["peer_last_tick"].copy(), position=arrays["peer_position"].copy(),
            velocity=arrays["peer_velocity"].copy(), target=arrays["peer_target"].copy(),
        )
