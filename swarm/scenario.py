"""One place that turns command-line choices into a runnable scenario: the preset with its
overrides, the ground map, the codec and the controller.  Both runtimes and every command
(run, eval, the nodes) build their scenario here, so the same flags mean the same run.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.config import Preset, get_preset
from sim.sensing import check_rate
from sim.spawn import SpawnConfig, SpawnError

from .errors import UsageError
from .faultplan import FaultPlan, load_fault_plan

__all__ = ["Scenario", "scenario_from_args", "build_grid", "make_codec", "make_controller", "PLANNERS", "CODECS",
           "planner_list", "small_scenario", "check_spawn", "spawn_from_arg", "spawn_usage_error"]

PLANNERS = ("frontier", "utility", "learned", "learned-shield", "learned-choice", "frontier-learned-nav", "random")
"""``frontier-learned-nav``: nearest-frontier waypoints flown by the learned navigation policy
behind the shield, an ablation that sets the navigation policy apart from the exploration one.
``learned-choice``: the learned candidate-choice head (:mod:`policies.choice`) picks among
cost-utility's candidate waypoints, flown by the classical navigator."""
CODECS = ("lossless", "latent")


def planner_list(text: str) -> list[str]:
    """``"learned-shield,utility"`` -> the named planners of :data:`PLANNERS`, in that order
    (an argparse type: unknown, repeated or no names are one-line errors)."""
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in PLANNERS]
    if bad or not names or len(set(names)) != len(names):
        unknown = f"unknown planner(s) {', '.join(bad)}: " if bad else ""
        raise argparse.ArgumentTypeError(f"{unknown}expected distinct planners out of {', '.join(PLANNERS)}, got {text!r}")
    return names


@dataclass(frozen=True)
class Scenario:
    """Everything that defines a run except the runtime: same scenario, same result.

    ``spawn``: where the robots start (:class:`sim.spawn.SpawnConfig`); given positions are
    stored in the scenario itself, so every process and container of a run reads the same ones
    from ``scenario.json`` without the file they came from.  ``faults``: the fault timeline
    (:mod:`swarm.faultplan`), stored in the scenario too, so the radio node reads the same one.
    """

    preset: Preset
    difficulty: float
    seed: int
    n_agents: int
    planner: str = "utility"
    codec: str = "lossless"
    map_path: str | None = None
    unfamiliar: str | None = None
    spawn: SpawnConfig = SpawnConfig()
    faults: FaultPlan | None = None

    def to_dict(self) -> dict:
        p = self.preset
        return {
            "preset": p.name, "difficulty": self.difficulty, "seed": self.seed, "n_agents": self.n_agents,
            "planner": self.planner, "codec": self.codec, "map_path": self.map_path, "unfamiliar": self.unfamiliar,
            "spawn": self.spawn.to_json(),
            "radio": {"loss": p.radio.loss, "latency_ticks": p.radio.latency_ticks, "noise_sigma": p.radio.noise_sigma,
                      "bandwidth": p.radio.bandwidth, "channel": p.radio.channel},
            "faults": None if self.faults is None else self.faults.to_json(),
            "trust": p.mind.trust, "soft_fusion": p.mind.soft_fusion, "line_of_sight": p.world.line_of_sight,
            "robot_sensing": p.world.robot_sensing, "sensor_fp": p.world.sensor_fp, "sensor_fn": p.world.sensor_fn,
                "max_steps": p.episode.max_steps,
        }

    def __post_init__(self) -> None:
        if not isinstance(self.n_agents, int) or self.n_agents < 1:
            raise ValueError(f"n_agents must be an integer >= 1, got {self.n_agents!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        if not 0.0 <= float(self.difficulty) <= 1.0:
            raise ValueError(f"difficulty must be in [0, 1], got {self.difficulty!r}")
        if self.planner not in PLANNERS:
            raise ValueError(f"unknown planner {self.planner!r} (known: {', '.join(PLANNERS)})")
        if self.codec not in CODECS:
            raise ValueError(f"unknown codec {self.codec!r} (known: {', '.join(CODECS)})")
        if not isinstance(self.spawn, SpawnConfig):
            raise ValueError(f"spawn must be a SpawnConfig, got {type(self.spawn).__name__}")
        for name in ("bandwidth", "channel"):
            v = getattr(self.preset.radio, name)
            if v is not None and not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"radio {name} must be a finite number of bytes/s > 0 (or None: unlimited), got {v!r}")
        if self.faults is not None:
            if not isinstance(self.faults, FaultPlan):
                raise ValueError(f"faults must be a FaultPlan, got {type(self.faults).__name__}")
            self.faults.check(self.n_agents, self.preset.episode.max_steps)
        check_rate("sensor_fp", self.preset.world.sensor_fp)
        check_rate("sensor_fn", self.preset.world.sensor_fn)

    @classmethod
    def from_file(cls, path: str | Path) -> Scenario:
        """The scenario a run wrote (``RUN_DIR/scenario.json``, :meth:`to_dict`); a ValueError
        naming the file and what is wrong with it otherwise."""
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise ValueError(f"{path}: no such scenario file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not a scenario file ({exc})") from None
        if not isinstance(d, dict):
            raise ValueError(f"{path}: not a scenario file (a JSON object is expected, got {type(d).__name__})")
        try:
            return cls.from_dict(d)
        except KeyError as exc:
            raise ValueError(f"{path}: the scenario lacks the key {exc}") from None
        except (TypeError, ValueError, AttributeError, OverflowError) as exc:
            raise ValueError(f"{path}: {exc}") from None

    @classmethod
    def from_dict(cls, d: dict) -> Scenario:
        """The inverse of :meth:`to_dict`; files written before robots could start elsewhere
        have no ``spawn`` and start in the centre clearing."""
        preset = get_preset(d["preset"]).with_overrides(
            radio={"loss": d["radio"]["loss"], "latency_ticks": d["radio"]["latency_ticks"], "noise_sigma": d["radio"]["noise_sigma"],
                   "bandwidth": d["radio"].get("bandwidth"), "channel": d["radio"].get("channel")},
            mind={"trust": d["trust"], "soft_fusion": bool(d.get("soft_fusion", True))},
            # Files written before robots sensed each other ran the paper's radio-only model.
            world={"line_of_sight": d["line_of_sight"], "robot_sensing": bool(d.get("robot_sensing", False)),
                   "sensor_fp": float(d.get("sensor_fp", 0.0)), "sensor_fn": float(d.get("sensor_fn", 0.0))},
            episode={"max_steps": d["max_steps"]},
        )
        faults = None if d.get("faults") is None else FaultPlan.from_json(d["faults"])
        return cls(preset, d["difficulty"], d["seed"], d["n_agents"], d["planner"], d["codec"], d["map_path"], d["unfamiliar"],
                   SpawnConfig.from_json(d.get("spawn", "centre")), faults)


def small_scenario(n: int = 3, steps: int = 300, planner: str = "utility", seed: int = 1, difficulty: float = 0.3,
                   **radio: float | int) -> Scenario:
    """A short run on the ``small`` preset: ``n`` robots, ``steps`` ticks, ``radio`` overrides
    (e.g. ``loss=0.2``).  Benchmarks and tests use it for runs that end in seconds."""
    overrides: dict[str, dict] = {"episode": {"max_steps": steps}}
    if radio:
        overrides["radio"] = radio
    preset = get_preset("small").with_overrides(**overrides)
    return Scenario(preset=preset, difficulty=difficulty, seed=seed, n_agents=n, planner=planner)


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    """Build a scenario from the options of :func:`swarm.args.add_scenario_args` and run flags."""
    preset = get_preset(args.preset)
    overrides: dict[str, dict] = {
        "radio": {"loss": args.loss, "latency_ticks": args.latency, "noise_sigma": float(args.noise),
                  "bandwidth": getattr(args, "bandwidth", None), "channel": getattr(args, "channel", None)},
        "world": {"line_of_sight": bool(args.line_of_sight), "robot_sensing": bool(getattr(args, "robot_sensing", True))},
    }
    for flag, name in (("--sensor-fp", "sensor_fp"), ("--sensor-fn", "sensor_fn")):
        rate = getattr(args, name, None)
        if rate is not None:
            try:
                overrides["world"][name] = check_rate(flag, rate)
            except ValueError as exc:
                raise UsageError(str(exc)) from None
    if not np.isfinite(args.noise) or args.noise < 0:
        raise UsageError(f"--noise must be a finite sigma >= 0, got {args.noise}")
    if args.trust is not None:
        overrides["mind"] = {"trust": args.trust}
    if getattr(args, "max_steps", None) is not None:
        overrides["episode"] = {"max_steps": args.max_steps}
    if args.map and args.unfamiliar:
        raise UsageError("--map and --unfamiliar are exclusive: choose one map source")
    spawn = spawn_from_arg(getattr(args, "spawn", "centre"))
    preset = preset.with_overrides(**overrides)
    n = getattr(args, "agents", 1)
    faults = None
    if getattr(args, "faults", None):
        faults = load_fault_plan(args.faults, n, preset.episode.max_steps, getattr(args, "runtime", None))
    return Scenario(
        preset=preset, difficulty=args.difficulty, seed=args.seed,
        n_agents=n, planner=getattr(args, "planner", "utility"),
        codec=getattr(args, "codec", "lossless"), map_path=args.map, unfamiliar=args.unfamiliar, spawn=spawn,
        faults=faults,
    )


def spawn_from_arg(text: str) -> SpawnConfig:
    """``--spawn centre|anywhere|FILE`` (a file is read now: :mod:`swarm.spawnfile`)."""
    from .spawnfile import SpawnFileError, parse_spawn

    try:
        return parse_spawn(text)
    except (SpawnFileError, ValueError) as exc:
        raise UsageError(f"--spawn: {exc}") from None


def spawn_usage_error(sc: Scenario, exc: SpawnError) -> UsageError:
    """The one-line error of a scenario whose robots cannot start (``exc``), saying which flag
    to change: a full centre clearing suggests ``--spawn anywhere``."""
    if sc.spawn.mode == "centre":
        return UsageError(f"{exc}; --spawn anywhere starts the robots across the map instead")
    if sc.spawn.mode == "anywhere":
        return UsageError(f"--spawn anywhere: {exc} (try fewer --agents)")
    if exc.index is None:
        return UsageError(f"--spawn: {exc} (--agents {sc.n_agents})")
    return UsageError(f"--spawn: {exc}")


def check_spawn(sc: Scenario, grid: np.ndarray | None = None) -> np.ndarray:
    """The start positions (N, 2) px of ``sc`` on ``grid`` (default :func:`build_grid`), drawn
    as both runtimes draw them; :class:`UsageError` (one line) when they are impossible.
    Commands call it before anything starts."""
    from agents.team import run_seeds
    from sim.spawn import start_positions

    grid = build_grid(sc) if grid is None else grid
    rng = np.random.default_rng(run_seeds(sc.seed)["spawn"])
    try:
        return start_positions(sc.spawn, sc.n_agents, grid, sc.preset.world, rng)
    except SpawnError as exc:
        raise spawn_usage_error(sc, exc) from None


def build_grid(sc: Scenario) -> np.ndarray:
    """The ground map (H, W) bool of a scenario: a user's file, an unfamiliar map, or Alg. 1."""
    from agents.team import run_seeds

    rng = np.random.default_rng(run_seeds(sc.seed)["world"])
    size = sc.preset.world.size
    clearing = sc.preset.world.clearing_radius
    if sc.map_path:
        from .mapio import MapFileError, load_grid

        try:
            return load_grid(sc.map_path)
        except MapFileError as exc:
            raise UsageError(str(exc)) from None
    if sc.unfamiliar:
        from sim import unfamiliar

        if sc.unfamiliar == "random":
            return unfamiliar.random_unfamiliar_map(size, rng, clearing_radius=clearing)
        if sc.unfamiliar not in unfamiliar.UNFAMILIAR_KINDS:
            raise UsageError(f"unknown unfamiliar map kind {sc.unfamiliar!r} (known: random, {', '.join(unfamiliar.UNFAMILIAR_KINDS)})")
        return unfamiliar.unfamiliar_map(sc.unfamiliar, size, rng, clearing_radius=clearing)
    from sim.mapgen import generate_map

    return generate_map(size, sc.difficulty, rng, clearing_radius=clearing)


def make_codec(sc: Scenario):
    """The map codec of a scenario; ``latent`` needs the preset's trained autoencoder."""
    if sc.codec == "lossless":
        from agents.codec import LosslessCodec

        return LosslessCodec()
    if sc.codec == "latent":
        try:
            from policies.latent_codec import LatentCodec, load_autoencoder
        except ImportError as exc:
            raise UsageError(f"the latent codec is not available in this checkout ({exc})") from None
        try:
            model = load_autoencoder(sc.preset.name)
        except (FileNotFoundError, ValueError) as exc:
            raise UsageError(str(exc)) from None
        return LatentCodec(model)
    raise UsageError(f"unknown codec {sc.codec!r} (known: {', '.join(CODECS)})")


def make_controller(sc: Scenario):
    """The controller of a scenario's planner (classical, or the learned policy's files)."""
    if sc.planner in ("frontier", "utility"):
        from agents.planning.controller import make_controller as make_classical

        return make_classical(sc.planner, sc.preset.world, sc.preset.episode)
    if sc.planner == "random":
        # the cheapest controller (middleware benchmarks, load tests): no planning at all
        from agents.simple import RandomWaypointController

        w = sc.preset.world
        return RandomWaypointController((w.size, w.size), macro_step=sc.preset.episode.macro_step,
                                        speed=w.max_velocity, dt=w.dt)
    if sc.planner == "learned-choice":
        try:
            from policies.choice_episodes import load_choice_controller
        except ImportError as exc:
            raise UsageError(f"the learned planner is not available in this checkout ({exc})") from None
        try:
            return load_choice_controller(sc.preset)
        except (FileNotFoundError, ValueError) as exc:
            raise UsageError(str(exc)) from None
    if sc.planner in ("learned", "learned-shield", "frontier-learned-nav"):
        try:
            from policies.controllers import load_learned_controller
        except ImportError as exc:
            raise UsageError(f"the learned planner is not available in this checkout ({exc})") from None
        try:
            if sc.planner == "frontier-learned-nav":
                return load_learned_controller(sc.preset, shield=True, waypoints="frontier")
            return load_learned_controller(sc.preset, shield=sc.planner == "learned-shield")
        except (FileNotFoundError, ValueError) as exc:
            raise UsageError(str(exc)) from None
    raise UsageError(f"unknown planner {sc.planner!r} (known: {', '.join(PLANNERS)})")
