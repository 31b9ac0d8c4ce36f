"""Learned controllers: the trained SAC actors behind the classical planner / navigator interfaces.

- :class:`LearnedNavigator` implements :class:`agents.types.Navigator` (navigation policy,
  Sec. 6.2): observation -> deterministic action in [-1, 1]^2 -> ``amax``-scaled acceleration.
- :class:`LearnedPlanner` implements :class:`agents.types.WaypointPlanner` (exploration policy,
  Sec. 6.3): observation -> waypoint ``(a + 1) / 2 * (W - 1, H - 1)`` px.
- :func:`load_learned_controller` puts both into the project's
  :class:`agents.planning.controller.HierarchicalController` (``reset(ids, seed)``,
  ``act(view) -> (accel, targets)``), so both runtimes load the learned policy the same way.

Weights: ``policies/weights/nav_<preset>.zip`` and ``expl_<preset>.zip``, each with a
``.json`` beside it (written by ``swarm train navigation|exploration``).  A missing file is a
FileNotFoundError naming the path and the command that trains it; a file for another
preset / observation layout is a ValueError.  There is never a fallback to another planner.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from agents.planning.shield import SafetyShield, ShieldParams
from agents.types import MindView, WaypointPlanner
from sim.config import Preset, get_preset

from .envs import scale_action
from .inference import batched_actions
from .observations import ObservationBuilder

__all__ = ["deterministic_actions", "policy_encoder", "LearnedNavigator", "LearnedPlanner", "load_learned_controller",
    "policy_paths", "load_policy",
           "WEIGHTS_DIR", "LEARNED_SHIELD"]

LEARNED_SHIELD = ShieldParams(goal_pull=0.5, slide_ticks=100, stall_ticks=30)
"""How the shield of planner ``learned-shield`` steers a replaced action (its
:meth:`~agents.planning.shield.ShieldParams.steering`; the check itself comes from the world,
:meth:`~agents.planning.shield.ShieldParams.from_world`): half of vmax toward the waypoint, a
100-tick slide along a wall that would otherwise hold the robot at rest, and 30 ticks of that
pull alone for a robot that barely moved in the 30 before.  The pull was chosen on navigation worlds
90001-90003 and checked on 90004-90024 (``docs/results_notes.md``)."""

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
_TASK_FILE = {"navigation": "nav", "exploration": "expl"}


def policy_paths(preset: str, task: str, weights_dir: str | Path | None = None) -> tuple[Path, Path]:
    """(weights .zip, metadata .json) of a preset's shipped policy."""
    d = Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR
    zp = d / f"{_TASK_FILE[task]}_{preset}.zip"
    return zp, zp.with_suffix(".json")


def _train_hint(task: str, preset: str, path: Path) -> str:
    return f"train it with: swarm train {task} --preset {preset} --out {path}"


def policy_encoder(meta: dict, preset: Preset):
    """The map autoencoder a policy was trained on, named by its metadata's ``autoencoder``
    (a path, relative to the working directory or to the repository; missing: the preset's
    shipped one).  Observations must be encoded by the very weights the policy learned from:
    its crop probe and frozen decoder were fitted to them.  ValueError when the file is gone,
    was a random development encoder, or no longer has the recorded ``autoencoder_sha256``."""
    import hashlib

    from .latent_codec import load_autoencoder, weights_path

    src = str(meta.get("autoencoder") or weights_path(preset.name))
    if src.startswith("random"):
        raise ValueError("this policy was trained on a random (untrained) encoder, for development only")
    path = Path(src)
    if not path.is_absolute() and not path.exists():
        path = WEIGHTS_DIR.parent.parent / src
    if not path.exists():
        raise ValueError(f"the autoencoder this policy was trained on, {src}, is missing")
    want = meta.get("autoencoder_sha256")
    if want and hashlib.sha256(path.read_bytes()).hexdigest() != want:
        raise ValueError(f"{src} is not the autoencoder this policy was trained on (sha256 differs)")
    if path.resolve() == Path(weights_path(preset.name)).resolve():
        return load_autoencoder(preset.name)  # also checks it fits the preset
    return load_autoencoder(path)


def load_policy(path: str | Path, task: str, preset: Preset, latent_dim: int = 2048):
    """The SB3 SAC model in ``path`` after checking its metadata against ``task``/``preset``."""
    from stable_baselines3 import SAC

    path = Path(path)
    meta_path = path.with_suffix(".json")
    if not path.exists():
        raise FileNotFoundError(f"no {task} policy weights at {path}; {_train_hint(task, preset.name, path)}")
    if not meta_path.exists():
        raise FileNotFoundError(f"no metadata {meta_path} beside {path}; {_train_hint(task, preset.name, path)}")
    meta = json.loads(meta_path.read_text())
    m = int(preset.mind.max_neighbours)
    want_dim = latent_dim + (6 if task == "navigation" else 4) + 4 * m
    problems = []
    if meta.get("format") != "swarm-sac/1":
        problems.append(f"format {meta.get('format')!r} is not 'swarm-sac/1'")
    if meta.get("task") != task:
        problems.append(f"it is a {meta.get('task')!r} policy, not {task!r}")
    if meta.get("preset") != preset.name:
        problems.append(f"it was trained for preset {meta.get('preset')!r}, not {preset.name!r}")
    if int(meta.get("obs_dim", -1)) != want_dim:
        problems.append(f"observation length {meta.get('obs_dim')} != {want_dim}")
    if problems:
        raise ValueError(f"{path} does not fit: {'; '.join(problems)}; {_train_hint(task, preset.name, path)}")
    try:
        model = SAC.load(path, device="cpu")
    except Exception as exc:  # noqa: BLE001 - any unreadable zip is the same user error
        raise ValueError(f"{path} is not a readable SB3 SAC file ({type(exc).__name__}: {exc})") from None
    if model.observation_space.shape != (want_dim,):
        raise ValueError(f"{path} takes observations of shape {model.observation_space.shape}, expected ({want_dim},)")
    return model, meta


def deterministic_actions(model, obs: np.ndarray) -> np.ndarray:
    """Deterministic actions (n, 2) in [-1, 1] of an SB3 SAC ``model``, batch-invariant: a
    robot's action is the same alone (a robot process) or in a batch (the embedded runtime),
    bit for bit (:func:`policies.inference.batched_actions`)."""
    return batched_actions(model, obs)[0]


class LearnedNavigator:
    """The navigation SAC actor as a :class:`agents.types.Navigator`.

    ``stuck`` is raised after ``max_ticks_per_target`` ticks on one target, or when the
    distance to the target has not shrunk by ``progress_eps`` px for ``stuck_ticks`` ticks
    (the classical navigator's rule: a robot pinned against a wall, or circling), so the
    planner picks another waypoint; the policy has no notion of an unreachable target.

    ``shield``: an :class:`agents.planning.shield.SafetyShield` the accelerations pass before
    they leave (planner ``learned-shield``); None: the policy acts alone, as in the paper.

    ``guide_ahead`` > 0 (px; the weights file's training setting, :meth:`from_file`): the
    policy observes the point that far ahead on the robot's grid path to its target instead
    of the target (:meth:`agents.planning.navigation.PathNavigator.points_ahead`), and the
    shield pulls toward it, as in training (:class:`policies.envs.NavEnvConfig`).
    """

    def __init__(self, model, builder: ObservationBuilder, amax: float, max_ticks_per_target: int = 600,
                 stuck_ticks: int = 100, progress_eps: float = 2.0, shield=None, retarget_px: float = 8.0,
                 guide_ahead: float = 0.0, world=None) -> None:
        self.model = model
        self.shield = shield
        self.guide_ahead = float(guide_ahead)
        self.guide = None
        if self.guide_ahead > 0:
            if world is None:
                raise ValueError("route guidance (guide_ahead > 0) needs the world's physics (world=WorldConfig)")
            from agents.planning.navigation import route_guide

            self.guide = route_guide(world)
        self.builder = builder
        self.amax = float(amax)
        self.max_ticks = int(max_ticks_per_target)
        self.stuck_ticks = int(stuck_ticks)
        self.progress_eps = float(progress_eps)
        self.retarget_px = float(retarget_px)
        self._since: dict[int, int] = {}
        self._best: dict[int, tuple[float, int]] = {}
        self._target: dict[int, np.ndarray] = {}

    @classmethod
    def from_file(cls, path: str | Path, preset: Preset, encoder, shield: bool = False) -> LearnedNavigator:
        model, meta = load_policy(path, "navigation", preset, int(encoder.latent_dim))
        guard = None
        if shield:
            guard = SafetyShield(ShieldParams.from_world(preset.world, **LEARNED_SHIELD.steering()))
        ahead = float(meta.get("args", {}).get("guide_ahead", 0.0) or 0.0)
        return cls(model, ObservationBuilder(encoder, preset), preset.world.max_acceleration, shield=guard,
                   guide_ahead=ahead, world=preset.world)

    def reset(self, ids: np.ndarray, rng=None) -> None:
        self._since = {}
        self._best = {}
        self._target = {}
        if self.shield is not None:
            self.shield.reset()
        if self.guide is not None:
            self.guide.reset(ids, 0)

    def accelerate(self, view: MindView, targets: np.ndarray, new_target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        goals = targets if self.guide is None else self.guide.points_ahead(view, targets, self.guide_ahead)
        obs = self.builder.navigation(view, goals)
        action, _ = batched_actions(self.model, obs)
        stuck = np.zeros(view.n, dtype=bool)
        dist = np.hypot(*(np.asarray(targets, dtype=np.float64).reshape(-1, 2) - view.pos).T)
        tick = int(view.tick)
        tgt = np.asarray(targets, dtype=np.float64).reshape(-1, 2)
        for i, rid in enumerate(view.ids.tolist()):
            # A waypoint re-chosen within ``retarget_px`` of the last one is the same target:
            # the learned planner re-picks nearly the same point every macro step when it is
            # stuck, and restarting the count each time would hide that it is stuck.
            moved = rid not in self._target or float(np.hypot(*(tgt[i] - self._target[rid]))) > self.retarget_px
            if (new_target[i] and moved) or rid not in self._since:
                self._since[rid] = tick
                self._best[rid] = (float(dist[i]), tick)
                self._target[rid] = tgt[i].copy()
            best, at = self._best[rid]
            if dist[i] < best - self.progress_eps:
                self._best[rid] = best, at = float(dist[i]), tick
            stuck[i] = tick - self._since[rid] >= self.max_ticks or tick - at >= self.stuck_ticks
        accel = scale_action(action, self.amax)
        if self.shield is not None:
            accel, _ = self.shield.filter(view, accel, goals=goals)
        return accel, stuck


class LearnedPlanner:
    """The exploration SAC actor as a :class:`agents.types.WaypointPlanner`.

    With a waypoint-proposal actor (``--map-decoder``), waypoints the navigator gave up on
    (:meth:`notify_stuck`) are blacklisted for that robot: for ``blacklist_ticks`` ticks the
    proposal skips the map cells within ``blacklist_radius`` px of them, as the classical
    frontier planners do with theirs.  The policy has no memory, so without it a robot whose
    waypoint lies behind a wall is sent to the same point every macro step for ever (seen on
    the results grid at d = 0.4: coverage frozen at 45 % from tick 900 to 3000).  Other actors
    ignore the blacklist (``blacklist_ticks = 0`` turns it off).
    """

    def __init__(self, model, builder: ObservationBuilder, blacklist_ticks: int = 300,
                 blacklist_radius: float = 12.0) -> None:
        self.model = model
        self.builder = builder
        self.blacklist_ticks = int(blacklist_ticks)
        self.blacklist_radius = float(blacklist_radius)
        fe = model.actor.features_extractor
        self._grid = int(fe.map_grid) if getattr(fe, "has_proposal", False) else 0
        self._blacklist: dict[int, list[tuple[np.ndarray, int]]] = {}
        self._proposed: dict[int, np.ndarray] = {}

    @classmethod
    def from_file(cls, path: str | Path, preset: Preset, encoder) -> LearnedPlanner:
        model, _ = load_policy(path, "exploration", preset, int(encoder.latent_dim))
        return cls(model, ObservationBuilder(encoder, preset))

    def reset(self, ids: np.ndarray, rng=None) -> None:
        self._blacklist = {}
        self._proposed = {}

    def notify_stuck(self, ids: np.ndarray, targets: np.ndarray, tick: int) -> None:
        """Robots ``ids`` (k,) gave up on waypoints ``targets`` (k, 2) px at ``tick``: those
        and the proposal cells they came from (the actor's residual can move a waypoint
        ~13 px off its cell, out of a disc around the waypoint alone) are blacklisted."""
        if not self._grid or self.blacklist_ticks <= 0:
            return
        for rid, t in zip(np.asarray(ids).reshape(-1).tolist(), np.asarray(targets, dtype=np.float64).reshape(-1, 2)):
            entries = self._blacklist.setdefault(int(rid), [])
            for point in (t, self._proposed.get(int(rid))):
                if point is not None and np.all(np.isfinite(point)):
                    entries.append((np.array(point, dtype=np.float64), int(tick)))

    def blocked_cells(self, rid: int, tick: int, shape: tuple[int, int]) -> np.ndarray:
        """(g, g) bool: the proposal grid's cells robot ``rid`` may not pick at ``tick``."""
        g = self._grid
        h, w = shape
        live = [(t, at) for t, at in self._blacklist.get(int(rid), []) if tick - at < self.blacklist_ticks]
        self._blacklist[int(rid)] = live
        out = np.zeros((g, g), dtype=bool)
        if not live:
            return out
        centres = (np.arange(g) + 0.5) / g
        cx, cy = centres[None, :] * w, centres[:, None] * h  # cell centres in px (x along columns)
        for t, _ in live:
            out |= np.hypot(cx - t[0], cy - t[1]) <= self.blacklist_radius + 0.5 * max(h, w) / g
        return out

    def choose(self, view: MindView, which: np.ndarray) -> np.ndarray:
        """Waypoints (n, 2) px; only the rows in ``which`` are computed (the others are NaN),
        so the encoder and decoder run for the robots that choose this tick and no others."""
        h, w = view.shape
        which = np.asarray(which, dtype=bool).reshape(view.n)
        out = np.full((view.n, 2), np.nan)
        rows = np.flatnonzero(which)
        if rows.size == 0:
            return out
        sub = view.subset(rows)
        scale = np.array([w - 1.0, h - 1.0])
        obs = self.builder.exploration(sub)
        if not self._grid:
            a, _ = batched_actions(self.model, obs)
            out[rows] = (a + 1.0) / 2.0 * scale
            return out
        import torch

        fe = self.model.actor.features_extractor
        tick = int(view.tick)
        with torch.no_grad():
            grids = fe.crop(torch.as_tensor(obs[:, :self.builder.latent_dim]))
        blocked = np.stack([self.blocked_cells(int(r), tick, (h, w)) for r in sub.ids])
        a, proposals = batched_actions(self.model, obs, blocked=blocked if blocked.any() else None, occupancy=grids)
        assert proposals is not None
        for rid, p in zip(sub.ids.tolist(), proposals):
            self._proposed[int(rid)] = (p.astype(np.float64) + 1.0) / 2.0 * scale
        out[rows] = (a + 1.0) / 2.0 * scale
        return out


def load_learned_controller(preset: str | Preset, weights_dir: str | Path | None = None, encoder=None,
                            shield: bool = False, waypoints: str = "learned"):
    """The learned hierarchical controller of ``preset``: exploration SAC picks a waypoint every
    macro step, navigation SAC flies to it.  ``encoder``: the map autoencoder of both (default:
    each policy's own, :func:`policy_encoder`).  ``shield``: the
    navigation policy's accelerations pass :class:`agents.planning.shield.SafetyShield`.
    ``waypoints="frontier"``: the classical nearest-frontier planner picks the waypoints instead
    (the navigation policy in the whole exploration loop, without the exploration policy).

    Raises FileNotFoundError (path + training command) or ValueError (mismatch); never falls back.
    """
    from agents.planning.controller import HierarchicalController

    from .latent_codec import load_autoencoder

    if waypoints not in ("learned", "frontier"):
        raise ValueError(f"waypoints must be 'learned' or 'frontier', got {waypoints!r}")
    p = get_preset(preset) if isinstance(preset, str) else preset
    nav_path, _ = policy_paths(p.name, "navigation", weights_dir)
    expl_path, _ = policy_paths(p.name, "exploration", weights_dir)
    needed = (("navigation", nav_path),) + ((("exploration", expl_path),) if waypoints == "learned" else ())
    for task, path in needed:
        if not path.exists():
            raise FileNotFoundError(f"no learned {task} policy for preset {p.name!r} at {path}; {_train_hint(task, p.name, path)}")
    if encoder is not None:
        nav_enc = expl_enc = encoder
    else:  # each policy reads the latents of the encoder it was trained on (one load per file)
        metas = {task: json.loads(path.with_suffix(".json").read_text()) for task, path in needed
                 if path.with_suffix(".json").exists()}
        loaded: dict[str, object] = {}

        def enc_of(task: str):
            meta = metas.get(task, {})
            key = str(meta.get("autoencoder", ""))
            if key not in loaded:
                loaded[key] = policy_encoder(meta, p) if meta else load_autoencoder(p.name)
            return loaded[key]

        nav_enc = enc_of("navigation")
        expl_enc = enc_of("exploration") if waypoints == "learned" else nav_enc
    nav = LearnedNavigator.from_file(nav_path, p, nav_enc, shield=shield)
    planner: WaypointPlanner
    if waypoints == "frontier":
        from agents.planning.frontier import FrontierParams, NearestFrontierPlanner

        planner = NearestFrontierPlanner(FrontierParams.from_world(p.world))
    else:
        planner = LearnedPlanner.from_file(expl_path, p, expl_enc)
    return HierarchicalController(planner, nav, macro_step=p.episode.macro_step, arrival_radius=15.0)
