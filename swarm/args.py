"""Argument types shared by the subcommands: each rejects bad input with a one-line message."""

from __future__ import annotations

import argparse

from sim.config import PRESETS

__all__ = ["preset_name", "difficulty", "positive_int", "nonneg_int", "int_list", "float_list", "probability", "seed_range",
           "add_scenario_args", "add_spawn_arg", "SPAWN_HELP", "argv_word", "bytes_rate", "bytes_rate_or_off",
           "sensor_rate"]

SPAWN_HELP = ("where the robots start: centre (the map's central clearing, as in the paper's tables; about 50 fit), "
              "anywhere (seeded, across the largest free region of the map) or FILE of x,y px per robot "
              "(.csv/.txt lines, .json list of [x, y], .npy (N, 2); see swarm/spawnfile.py)")


def argv_word(value: object) -> str:
    """``value`` as a command-line word that parses back to the very same value: a float in
    its short ``:g`` form where that is exact (``30``, ``0.3``), else by ``repr``, which always
    round-trips (``:g`` alone keeps 6 digits, so 0.123456789 would reach the nodes as 0.123457)."""
    if not isinstance(value, float):
        return str(value)
    short = f"{value:g}"
    return short if float(short) == value else repr(value)


def preset_name(text: str) -> str:
    if text not in PRESETS:
        raise argparse.ArgumentTypeError(f"unknown preset {text!r} (known: {', '.join(sorted(PRESETS))})")
    return text


def _number(text: str, cast, lo: float, hi: float, what: str):
    """``cast(text)`` if it lies in [lo, hi], else an ArgumentTypeError naming ``what``."""
    try:
        v = cast(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if not lo <= v <= hi:
        raise argparse.ArgumentTypeError(f"expected {what}, got {v}")
    return v


def bytes_rate(text: str) -> float:
    """An airtime limit in bytes/s: a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected bytes/s > 0, got {text!r}") from None
    if not (v > 0 and v != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number of bytes/s > 0, got {text!r}")
    return v


def bytes_rate_or_off(text: str) -> float:
    """An airtime limit in bytes/s, or ``off`` (unlimited, returned as inf)."""
    if text.strip() == "off":
        return float("inf")
    try:
        return bytes_rate(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a finite number of bytes/s > 0 or 'off', got {text!r}") from None


def sensor_rate(text: str) -> float:
    """A sensor error rate in [0, 1)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a rate in [0, 1), got {text!r}") from None
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"expected a rate in [0, 1), got {v}")
    return v


def difficulty(text: str) -> float:
    try:
        d = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"difficulty must be a number in [0, 1], got {text!r}") from None
    if not 0.0 <= d <= 1.0:
        raise argparse.ArgumentTypeError(f"difficulty must be in [0, 1], got {d}")
    return d


def probability(text: str) -> float:
    return _number(text, float, 0.0, 1.0, "a probability in [0, 1]")


def positive_int(text: str) -> int:
    return _number(text, int, 1, float("inf"), "a positive integer (>= 1)")


def nonneg_int(text: str) -> int:
    return _number(text, int, 0, float("inf"), "a non-negative integer")


def int_list(text: str) -> list[int]:
    """``"1,5,10"`` -> [1, 5, 10] (each >= 1)."""
    return [positive_int(t.strip()) for t in text.split(",") if t.strip()] or _empty(text)


def float_list(text: str) -> list[float]:
    """``"0.1,0.2"`` -> [0.1, 0.2] (each finite and >= 0)."""
    out = []
    for t in text.split(","):
        t = t.strip()
        if not t:
            continue
        try:
            v = float(t)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {t!r}") from None
        if not (v == v and v >= 0 and v != float("inf")):
            raise argparse.ArgumentTypeError(f"expected finite non-negative numbers, got {t!r}")
        out.append(v)
    return out or _empty(text)


def difficulty_list(text: str) -> list[float]:
    return [difficulty(t.strip()) for t in text.split(",") if t.strip()] or _empty(text)


def seed_range(text: str) -> list[int]:
    """``"90101-90112"`` or ``"90101,90105"`` -> seeds; argparse error on anything else."""
    out: list[int] = []
    try:
        for part in (t.strip() for t in text.split(",") if t.strip()):
            if "-" in part:
                lo, hi = (int(v) for v in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                out += list(range(lo, hi + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seeds like 90101-90112 or 1,2,3, got {text!r}") from None
    if not out or min(out) < 0:
        raise argparse.ArgumentTypeError(f"expected non-negative seeds, got {text!r}")
    return out


def _empty(text: str):
    raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}")


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    """Options every run-like command shares: preset, map, seed, radio."""
    p.add_argument("--preset", type=preset_name, default="small", help="paper (512x512) or small (256x256)")
    p.add_argument("--difficulty", type=difficulty, default=0.3, help="map difficulty d in [0, 1] (Algorithm 1)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="run seed: map, spawns, radio and planners derive from it")
    p.add_argument("--map", default=None, help="run on this occupancy grid instead (PNG, dark = obstacle, or .npy of booleans)")
    p.add_argument("--unfamiliar", default=None, metavar="KIND", help="run on a handcrafted unfamiliar map of this kind (or 'random')")
    p.add_argument("--loss", type=probability, default=0.0, help="radio loss probability per message and link")
    p.add_argument("--latency", type=nonneg_int, default=0, help="radio latency (ticks)")
    p.add_argument("--noise", type=float, default=0.0, help="Gaussian noise sigma on latent payloads")
    p.add_argument("--trust", type=probability, default=None, help="fusion trust beta (default: the preset's 0.8)")
    p.add_argument("--line-of-sight", action="store_true", help="ray-cast sensing instead of the paper's disk")
    add_spawn_arg(p)


def add_spawn_arg(p: argparse.ArgumentParser) -> None:
    """``--spawn centre|anywhere|FILE`` (read by :func:`swarm.scenario.scenario_from_args`)."""
    p.add_argument("--spawn", default="centre", metavar="centre|anywhere|FILE", help=SPAWN_HELP)
