"""``swarm eval results``: the learned policy's results page (``docs/results.md``).

One command measures and writes everything the page shows, on the same seeds for every
planner (episode e of a cell uses run seed ``--seed + e``):

1. the navigation policy on held-out worlds, alone and behind the safety shield, beside its
   classical teacher (arrival and collision rates, both collision rules);
2. the paper's Tables 3 and 4 (time and summed distance to 80 %) for the learned hierarchical
   policy beside nearest-frontier and cost-utility, with coverage-vs-time curves per N;
3. the unfamiliar-map test (Sec. 7.2) for the same planners.

``learned-shield`` is the learned policy with its accelerations filtered by
:class:`agents.planning.shield.SafetyShield` (a change of design on top of the paper).

The figures and per-episode logs go to ``<out without .md>/`` next to the page.  Times are
simulated seconds; an episode that never reaches 80 % counts as the tick limit.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sim.config import get_preset

from .args import difficulty_list, int_list, positive_int, seed_range
from .errors import UsageError
from .evaluation import NAV_ROWS, aggregate, check_spawns, map_in_workers, mean_curve, nav_args, nav_job, run_all, seeded_scenarios
from .executors import Executor, uses_executor
from .scenario import planner_list

__all__ = ["register_results", "main_results", "DEFAULT_COLUMNS"]

DEFAULT_COLUMNS = ("learned", "learned-shield", "frontier", "utility")
"""The planners of the exploration tables unless ``--planners`` names others (any of
:data:`swarm.scenario.PLANNERS`): the learned policy, alone and shielded, beside both classical ones."""


def register_results(esub: argparse._SubParsersAction, common) -> None:
    r = esub.add_parser("results", help="the learned policy's results page beside both classical planners")
    r.add_argument("--agents", type=int_list, default=[5, 10])
    r.add_argument("--difficulty", type=difficulty_list, default=[0.1, 0.2, 0.3, 0.4])
    r.add_argument("--unfamiliar-agents", type=int_list, default=[10])
    r.add_argument("--unfamiliar-episodes", type=positive_int, default=1)
    r.add_argument("--nav-seeds", type=seed_range, default=seed_range("90101-90112"), metavar="SEEDS",
                   help="held-out navigation worlds, none of which a trainer selects on (those evaluate on 90001-90003); "
                        "difficulty is drawn per world, so a few worlds swing the rates by tens of points")
    r.add_argument("--nav-ticks", type=positive_int, default=800, help="ticks per navigation world")
    r.add_argument("--planners", type=planner_list, default=list(DEFAULT_COLUMNS),
                   help="comma-separated columns of the exploration tables, in order")
    r.add_argument("--notes", default=None, help="a markdown file appended to the page (the reading of the numbers)")
    common(r)
    r.set_defaults(func=main_results)


def _nav_section(preset_name: str, seeds: list[int], ticks: int, workers: int | Executor = 1) -> tuple[list[str], dict]:
    """Held-out navigation check of the shipped policy and of its teacher, one job per
    (row, world) on ``workers`` (an executor, or that many local processes)."""
    from policies.controllers import LEARNED_SHIELD, load_policy, policy_paths
    from policies.sac.evaluation import merge_navigation_evals

    preset = get_preset(preset_name)
    path, _ = policy_paths(preset_name, "navigation")
    _, meta = load_policy(path, "navigation", preset)
    args = nav_args(preset, meta)
    jobs = [(preset_name, row, int(s), int(ticks)) for row in NAV_ROWS for s in seeds]
    done = []
    with tqdm(total=len(jobs), desc="navigation worlds", unit="world") as bar:
        for ev in map_in_workers(nav_job, jobs, workers):
            done.append(ev)
            bar.update(1)
    rows = {row: merge_navigation_evals([ev for (_, r, _, _), ev in zip(jobs, done) if r == row]) for row in NAV_ROWS}
    md = ["## Navigation policy on held-out worlds\n",
          f"`{path.name}`: {meta.get('timesteps')} SAC transitions after the warm start "
          f"({_warm_start(meta)}); {args.n_agents} robots per world, targets "
          f"{args.target_max_px and f'20-{args.target_max_px:.0f}' or 'anywhere'} px away, {args.target_timeout} ticks per target; "
          f"worlds {', '.join(map(str, seeds))}; the targets set in each world's first {ticks} ticks are counted, "
          f"each followed to its end (the world runs up to {args.target_timeout} ticks longer, so every counted "
          "target had its full time limit and none is cut short; the robots fly later targets meanwhile).  A target "
          "episode ends on arrival (within 15 px), "
          "on a collision or at the time limit; the paper's rule counts a collision when the current velocity leads "
          "into an obstacle's collision radius (or within 2 radii of a robot) next step, the world's rule when the "
          "world actually stopped the robot.  After a collision the robot restarts at rest at a random free spot "
          "(as a Gymnasium reset would), so each target episode is a fresh trial; the teacher keeps the paper's "
          "rule too (`NavParams.paper_rule`).  With the shield (`agents.planning.shield.SafetyShield`) the "
          "policy's accelerations pass the classical avoidance check first; a replaced action is searched "
          f"around the policy's plus {LEARNED_SHIELD.goal_pull} vmax toward the target, and a robot the check "
          f"would still hold at rest slides along the wall for {LEARNED_SHIELD.slide_ticks} ticks (or takes the "
          "most goal-ward free heading when it can slide neither way); a robot that moved less than "
          f"{LEARNED_SHIELD.stall_px:g} px in {LEARNED_SHIELD.stall_ticks} ticks, its target still away, follows that pull "
          "alone for as many ticks.  A robot "
          "that stalls holds its target until the time limit and counts as a timeout."
          + (f"  Route guidance (`--guide-ahead {args.guide_ahead:g}`, the policy's training setting): every controller "
             f"row's policy observes, in place of its target, the point {args.guide_ahead:g} px ahead on its grid path to "
             "the target over its own fused map (`PathNavigator.points_ahead`), and the shield pulls toward that point; "
             "arrival and rewards keep the real target.  The teacher follows the same paths." if args.guide_ahead else "")
          + "\n",
          "| controller | target episodes | arrived | collision (paper rule) | collision (world stopped it) | timeout | mean "
          "ticks to arrive | collisions by kind | actions the shield replaced |",
          "|---|---|---|---|---|---|---|---|---|"]
    for name, ev in rows.items():
        fin = max(ev["finished"], 1)
        mt = ev["mean_ticks_to_arrive"]
        kinds = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in ev.get("collision_kinds", {}).items()) or "-"
        md.append(f"| {name} | {ev['finished']} | {ev['arrived']} ({100 * ev['arrived'] / fin:.1f} %) | "
                  f"{ev['collided']} ({100 * ev['collided'] / fin:.1f} %) | {ev['world_collided']} "
                  f"({100 * ev['world_collided'] / fin:.1f} %) | {ev['timeout']} | {'-' if mt is None else f'{mt:.0f}'} | {kinds} | "
                  f"{100 * ev.get('shielded_share', 0.0):.1f} % |")
    md.append("")
    return md, rows


def _training_section(preset_name: str, choice: bool = False) -> list[str]:
    """How each shipped policy was trained, from the metadata beside its weights."""
    from policies.controllers import policy_paths

    md = ["## How the shipped policies were trained\n",
        "| policy | RL transitions | warm start | reward scale | lr | network | wall time | kept evaluation |",
          "|---|---|---|---|---|---|---|---|"]
    for task in ("navigation", "exploration"):
        _, meta_path = policy_paths(preset_name, task)
        meta = json.loads(meta_path.read_text())
        a = meta.get("args", {})
        best = (meta.get("best") or {})
        md.append(f"| {task} | {meta.get('timesteps')} (SAC) | {_warm_start(meta)} | {a.get('reward_scale', 1.0)} | "
                  f"{a.get('learning_rate')} | {a.get('features') or 'default'} features"
                  + (f" + {a['probe_side']}x{a['probe_side']} crop probe" if a.get("probe_side") else "")
                  + (f", route guidance {a['guide_ahead']:g} px ahead" if a.get("guide_ahead") else "")
                  + (" + frozen autoencoder decoder to the 37x37 crop + CNN" if a.get("crop_decoder") else "")
                  + (f" + frozen autoencoder decoder to the {a.get('map_grid', 32)}x{a.get('map_grid', 32)} exploration map "
                     "centred on the robot + CNN, waypoint proposal as the mean (ProposalActor)"
                     + (f" with a learned neighbour-distance score over {a['neighbour_knots']} cells"
                        if a.get("neighbour_knots") else "")
                     if a.get("map_decoder") else "")
                  + f", {meta.get('net_arch')} LeakyReLU | "
                  f"{meta.get('wall_s', 0) / 60:.0f} min | at {best.get('timesteps', '-')} transitions |")
    if choice:
        md.append(_choice_row(preset_name))
    md.append("")
    return md


def _choice_row(preset_name: str) -> str:
    """The training row of the candidate-choice head (planner ``learned-choice``)."""
    from policies.choice_episodes import choice_path

    doc = json.loads(choice_path(preset_name).read_text())
    rl, clone, best, a = doc["rl"], doc["clone"], doc["kept_evaluation"], doc["args"]
    return (f"| exploration, candidate choice (`learned-choice`) | {rl['transitions']} of {rl['transitions_run']} run "
            f"(evolution strategies, {a['generations']} generations) | behaviour cloning of cost-utility, {clone['labels']} "
            f"choices, agreement {clone['val_agreement']:.3f} on validation choices | - | {a['es_lr']} x RMS | "
            f"{len(doc['features'])} features per candidate, linear + {doc['hidden']} tanh units, scored per candidate | "
            f"{doc['train_seconds'] / 60:.0f} min | {best['name']}: x{best['val_speedup_geo']:.3f} the "
            f"speed of cost-utility on {len(doc['validation_tasks'])} validation worlds ({rl['kept_because']}) |")


def _verdict_section(tables: dict, utables: dict, cells: list[tuple], ucells: list[tuple]) -> list[str]:
    """Each non-classical planner's T80 against cost-utility's, cell by cell: the goal the
    learned exploration is measured by (no worse in at least 6 of 8 cells and in the mean, on
    unfamiliar maps too, every episode reaching 80 %)."""
    if "utility" not in tables:
        return []
    md = ["## Learned planners against cost-utility (T80, lower is better)\n",
          "| planner | cells no worse than cost-utility | mean T80 (planner / cost-utility) | unfamiliar kinds no worse | "
          "unfamiliar mean T80 | episodes reaching 80 % |", "|---|---|---|---|---|---|"]
    for p in tables:
        if p in ("utility", "frontier"):
            continue
        t, u = tables[p], tables["utility"]
        ok = sum(t[c]["time_mean"] <= u[c]["time_mean"] for c in cells if c in t and c in u)
        tm, um = np.mean([t[c]["time_mean"] for c in cells]), np.mean([u[c]["time_mean"] for c in cells])
        ut, uu = utables.get(p, {}), utables.get("utility", {})
        uc = [c for c in ucells if c in ut and c in uu]
        uok = sum(ut[c]["time_mean"] <= uu[c]["time_mean"] for c in uc)
        utm = np.mean([ut[c]["time_mean"] for c in uc]) if uc else float("nan")
        uum = np.mean([uu[c]["time_mean"] for c in uc]) if uc else float("nan")
        reached = sum(t[c]["reached"] for c in cells) + sum(ut[c]["reached"] for c in uc)
        total = sum(t[c]["episodes"] for c in cells) + sum(ut[c]["episodes"] for c in uc)
        md.append(f"| {p} | {ok} of {len(cells)} | {tm:.1f} / {um:.1f} s | {uok} of {len(uc)} | {utm:.1f} / {uum:.1f} s | "
                  f"{reached} of {total} |")
    md.append("")
    return md


def _warm_start(meta: dict) -> str:
    bc = (meta.get("tricks") or {}).get("behaviour_cloning")
    if not bc:
        return "none"
    return (f"behaviour cloning of {bc['teacher'].rsplit('.', 1)[-1]}, {bc['rounds']} DAgger rounds, "
            f"{bc.get('labelled_states', bc.get('transitions'))} labelled states"
            + (f", then {bc['final_epochs']} epochs on all of them" if bc.get("final_epochs") else "")
            + ", kept " + str(bc.get("kept") or f"round {bc.get('kept_round', bc['rounds'])}"))


def _cell(table: dict, key: tuple, field: str, fmt: str) -> str:
    v = table.get(key)
    if v is None:
        return "-"
    return f"{v[field + '_mean']:{fmt}} ± {v[field + '_std']:{fmt}} ({v['reached']}/{v['episodes']})"


def _side_by_side(title: str, key_names: tuple[str, str], keys: list[tuple], tables: dict, field: str, fmt: str) -> list[str]:
    """A markdown table: one row per cell key, one column per planner."""
    planners = list(tables)
    md = [f"## {title}\n", f"| {key_names[0]} | {key_names[1]} | " + " | ".join(planners) + " |",
          "|---|---|" + "---|" * len(planners)]
    for a, b in keys:
        label = f"{b:.2f}" if isinstance(b, float) else str(b)
        md.append(f"| {a} | {label} | " + " | ".join(_cell(tables[p], (a, b), field, fmt) for p in planners) + " |")
    md.append("")
    return md


def _limit(args: argparse.Namespace) -> int:
    return int(args.max_steps or get_preset(args.preset).episode.max_steps)


def _by_n_section(tables: dict, agents: list[int]) -> tuple[list[str], dict]:
    """Per N, the mean over difficulties of each planner's T80 and of the other measures
    DESIGN asks for: coverage-curve area (:func:`sim.metrics.curve_area` over the tick limit),
    overlap ratio (cells explored per robot summed / cells explored by the team), bytes sent per
    robot per simulated second, collisions per episode.  ``tables`` maps each planner shown, in column order, to the
    :func:`swarm.evaluation.aggregate` table keyed by (N, d)."""
    measures = (("t80", "time_mean", ".1f"), ("curve_area", "curve_area_mean", ".3f"),
                ("overlap", "overlap_mean", ".2f"), ("bytes_per_robot_s", "bytes_per_robot_s_mean", ".0f"),
                ("collisions", "collisions_mean", ".1f"))
    planners = list(tables)
    summary: dict[int, dict[str, dict[str, float]]] = {}
    for n in agents:
        summary[n] = {name: {p: float(np.mean([v[field] for (nn, _), v in tables[p].items() if nn == n])) for p in planners}
                      for name, field, _ in measures}
    md = ["\n## T80 by N (mean over difficulties)\n",
          "| N | " + " | ".join(planners) + f" | collisions per episode ({' / '.join(planners)}) |",
          "|---|" + "---|" * (len(planners) + 1)]
    for n in agents:
        t, c = summary[n]["t80"], summary[n]["collisions"]
        md.append(f"| {n} | " + " | ".join(f"{t[p]:.1f}" for p in planners) + " | " + " / ".join(f"{c[p]:.1f}" for p in planners) + " |")
    md += ["\n## Other measures by N (mean over difficulties)\n",
           "Coverage-curve area: the mean explored fraction over the whole tick limit, an episode's final "
           "value held after it stops (higher is faster).  Overlap: "
           "the cells each robot explored itself, summed, over the cells the team explored (1 = no cell "
           "explored twice).  Bytes: sent per robot per simulated second, all message kinds.\n",
           "| N | measure | " + " | ".join(planners) + " |", "|---|---|" + "---|" * len(planners)]
    for n in agents:
        for name, _, fmt in measures[1:4]:
            md.append(f"| {n} | {name.replace('_', ' ')} | " + " | ".join(f"{summary[n][name][p]:{fmt}}" for p in planners) + " |")
    md.append("")
    return md, summary


@uses_executor
def main_results(args: argparse.Namespace, executor: Executor) -> int:
    from sim.unfamiliar import UNFAMILIAR_KINDS

    from .plots import plot_curves

    try:
        from policies.controllers import load_learned_controller

        load_learned_controller(args.preset, shield=True)  # the learned files exist and fit, before any episode runs
    except (FileNotFoundError, ValueError, ImportError) as exc:
        raise UsageError(f"the learned planner cannot be loaded: {str(exc).splitlines()[0]}") from None
    if "learned-choice" in args.planners:
        try:
            from policies.choice_episodes import load_choice_controller

            load_choice_controller(args.preset)
        except (FileNotFoundError, ValueError, ImportError) as exc:
            raise UsageError(f"planner learned-choice cannot be loaded: {str(exc).splitlines()[0]}") from None
    cells = [lambda s, n=n, d=d: replace(s, n_agents=n, difficulty=d) for n in args.agents for d in args.difficulty]
    ucells = [lambda s, n=n, k=k: replace(s, n_agents=n, unfamiliar=k) for n in args.unfamiliar_agents for k in UNFAMILIAR_KINDS]
    uargs = argparse.Namespace(**{**vars(args), "episodes": args.unfamiliar_episodes})
    check_spawns(seeded_scenarios(args, args.planners[0], cells) + seeded_scenarios(uargs, args.planners[0], ucells))
    page = Path(args.out)
    art = page.with_suffix("")
    art.mkdir(parents=True, exist_ok=True)
    md = [f"# Results: learned hierarchical policy vs. classical planners (preset `{args.preset}`)", "",
          f"Written by `swarm eval results --preset {args.preset} --agents {','.join(map(str, args.agents))} "
          f"--difficulty {','.join(map(str, args.difficulty))} --episodes {args.episodes} --seed {args.seed}"
          + (f" --max-steps {args.max_steps}" if args.max_steps else "")
          + (f" --planners {','.join(args.planners)}" if list(args.planners) != list(DEFAULT_COLUMNS) else "")
          + (f" --unfamiliar-episodes {args.unfamiliar_episodes}" if args.unfamiliar_episodes != 1 else "")
          + (f" --spawn {args.spawn}" if args.spawn != "centre" else "")
          + f" --out {args.out}`.  Tick limit {_limit(args)} ticks ({_limit(args) * get_preset(args.preset).world.dt:.0f} s).  "
          "Simulated times; the same seeds (maps, spawns, radio draws) for every planner; lossless codec "
          f"unless `--codec` says otherwise (here: {args.codec}).", ""]
    if args.notes and not Path(args.notes).is_file():
        raise UsageError(f"--notes {args.notes}: no such file")
    md += _training_section(args.preset, choice="learned-choice" in args.planners)
    nav_md, nav_rows = _nav_section(args.preset, list(args.nav_seeds), int(args.nav_ticks), executor)
    md += nav_md
    tables: dict[str, dict[tuple, dict[str, float]]] = {}
    curves: dict[int, dict[str, list[list[float]]]] = {}
    for planner in args.planners:
        res = run_all(seeded_scenarios(args, planner, cells), executor, art / "grid" / planner, f"grid {planner}")
        tables[planner] = aggregate(res, ("n_agents", "difficulty"))
        for r in res:
            curves.setdefault(r["scenario"]["n_agents"], {}).setdefault(planner, []).append(r["curve"])
    dt = 0.1
    cells_nd = [(n, d) for n in args.agents for d in args.difficulty]
    md += _side_by_side("Table 3: average time (s) to 80 % exploration (episodes reaching 80 % in brackets)",
                        ("N", "d"), cells_nd, tables, "time", ".1f")
    md += _side_by_side("Table 4: average summed distance (px) to 80 %", ("N", "d"), cells_nd, tables, "distance", ".0f")
    by_n_md, summary = _by_n_section(tables, list(args.agents))
    md += by_n_md
    for n in args.agents:
        plot_curves({p: mean_curve(curves[n][p]) for p in args.planners}, dt, art / f"coverage_N{n}.png",
                    f"mean coverage, N={n} ({args.episodes} episodes x {len(args.difficulty)} difficulties)")
    md.append("")
    md += [f"![coverage N={n}]({art.name}/coverage_N{n}.png)" for n in args.agents]
    md.append("")
    utables = {}
    for planner in args.planners:
        res = run_all(seeded_scenarios(uargs, planner, ucells), executor, art / "unfamiliar" / planner, f"unfamiliar {planner}")
        utables[planner] = aggregate(res, ("n_agents", "unfamiliar"))
    md += _side_by_side(f"Unfamiliar maps (Sec. 7.2): time (s) to 80 %, {args.unfamiliar_episodes} episode(s) per kind",
                        ("N", "map kind"), [(n, k) for n in args.unfamiliar_agents for k in UNFAMILIAR_KINDS],
                        utables, "time", ".1f")
    md.append("")
    md += _verdict_section(tables, utables, cells_nd, [(n, k) for n in args.unfamiliar_agents for k in UNFAMILIAR_KINDS])
    if args.notes:
        md += [Path(args.notes).read_text().rstrip(), ""]
    page.write_text("\n".join(md) + "\n")
    (art / "summary.json").write_text(json.dumps({
        "navigation": nav_rows, "t80_by_n": {str(k): v for k, v in summary.items()},
        "grid": {p: {f"{n},{d}": v for (n, d), v in t.items()} for p, t in tables.items()},
        "unfamiliar": {p: {f"{n},{k}": v for (n, k), v in t.items()} for p, t in utables.items()},
    }, indent=1, default=float) + "\n")
    print("\n".join(md))
    print(f"-> {page} (figures and logs in {art}/)")
    return 0
