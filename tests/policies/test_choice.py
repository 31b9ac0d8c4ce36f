"""The candidate-choice head: its features reproduce cost-utility's choice, its scores are per
row (batch-invariant), its files round-trip exactly and bad ones are refused in one line, and
the clone's fit is deterministic and learns a known scorer."""

import json

import numpy as np
import pytest

from agents.codec import LosslessCodec
from agents.planning.controller import make_controller
from agents.team import EmbeddedTeam
from policies.choice import FEATURES, ChoiceScorer, load_scorer, save_scorer
from policies.choice_episodes import Task, choice_controller, load_choice_controller, run_task, task_grid
from policies.train_choice import agreement, fit_clone, make_tasks
from sim.config import get_preset

PRESET = get_preset("small")
U, V = FEATURES.index("utility_claimed"), FEATURES.index("cost_relative")


def _cost_utility_scorer(hidden: int = 4) -> ChoiceScorer:
    """Cost-utility's own rule, ``U - V``, written as a scorer (the tanh layer switched off)."""
    s = ChoiceScorer(hidden)
    w = s.unflat()[0]
    w[U], w[V] = 1.0, -1.0
    return s


def _trajectory(controller, task: Task, ticks: int) -> np.ndarray:
    team = EmbeddedTeam(task_grid(PRESET, task), PRESET, task.n_agents, controller, LosslessCodec(), seed=task.seed)
    out = []
    for _ in range(ticks):
        team.step()
        out.append(team.state.pos.copy())
    return np.array(out)


@pytest.mark.parametrize("task", [Task(1101, 4, 0.3), Task(1102, 6, 0.15)])
def test_features_hold_cost_utility_rule(task):
    """A scorer of exactly ``U - V`` on the features flies the same trajectories as the
    cost-utility planner: the features are the quantities cost-utility decides on."""
    ref = _trajectory(make_controller("utility", PRESET.world, PRESET.episode), task, 150)
    mine = _trajectory(choice_controller(PRESET.world, PRESET.episode, _cost_utility_scorer()), task, 150)
    assert np.array_equal(ref, mine)


def test_recording_flies_the_teacher_and_labels_its_picks():
    labels: list = []
    task = Task(1103, 4, 0.25)
    ref = _trajectory(make_controller("utility", PRESET.world, PRESET.episode), task, 120)
    rec = _trajectory(choice_controller(PRESET.world, PRESET.episode, ChoiceScorer(), record=labels), task, 120)
    assert np.array_equal(ref, rec)
    assert len(labels) >= 4
    teacher = _cost_utility_scorer()
    for feats, k in labels:
        assert feats.shape == (feats.shape[0], len(FEATURES)) and 0 <= k < feats.shape[0]
        assert np.isfinite(feats).all()
        assert (feats[:, U] <= feats[:, FEATURES.index("utility")] + 1e-12).all()  # claims only lower U
        assert feats[:, V].max() == pytest.approx(1.0)
        s = teacher.score(feats)
        assert s[k] == s.max()


def test_scores_are_per_row_bit_for_bit():
    rng = np.random.default_rng(3)
    s = ChoiceScorer(6, theta=rng.standard_normal(ChoiceScorer(6).size))
    for n in (1, 2, 7, 33, 200):
        f = rng.uniform(-1, 3, size=(n, len(FEATURES)))
        whole = s.score(f)
        alone = np.array([s.score(f[k:k + 1])[0] for k in range(n)])
        assert np.array_equal(whole, alone)


def test_scorer_file_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(4)
    s = ChoiceScorer(4, theta=rng.standard_normal(ChoiceScorer(4).size))
    save_scorer(s, tmp_path / "c.json", {"preset": "small"})
    back, doc = load_scorer(tmp_path / "c.json")
    assert np.array_equal(back.theta, s.theta) and back.hidden == 4 and doc["preset"] == "small"


@pytest.mark.parametrize("edit,message", [
    (lambda d: d.update(format="other/1"), "not a choice policy file"),
    (lambda d: d.update(features=["utility"]), "features"),
    (lambda d: d.update(theta=d["theta"][:-1]), "expected"),
    (lambda d: d.update(theta=[float("nan")] * len(d["theta"])), "non-finite"),
    (lambda d: d.pop("hidden"), "bad choice policy parameters"),
])
def test_bad_scorer_files_are_refused_in_one_line(tmp_path, edit, message):
    save_scorer(ChoiceScorer(4), tmp_path / "c.json", {"preset": "small"})
    doc = json.loads((tmp_path / "c.json").read_text())
    edit(doc)
    (tmp_path / "c.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=message) as err:
        load_scorer(tmp_path / "c.json")
    assert "\n" not in str(err.value)


def test_missing_or_foreign_policy_files(tmp_path):
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a choice policy file"):
        load_scorer(tmp_path / "junk.json")
    with pytest.raises(FileNotFoundError, match="swarm train choice"):
        load_choice_controller("paper", tmp_path / "none.json")
    save_scorer(ChoiceScorer(4), tmp_path / "c.json", {"preset": "paper"})
    with pytest.raises(ValueError, match="for preset 'paper', not 'small'"):
        load_choice_controller("small", tmp_path / "c.json")


def _synthetic_labels(rng, teacher: ChoiceScorer, n: int) -> list:
    out = []
    for _ in range(n):
        f = rng.uniform(0, 1, size=(int(rng.integers(2, 9)), len(FEATURES)))
        out.append((f, int(np.argmax(teacher.score(f)))))
    return out


def test_rule_start_is_cost_utility_exactly():
    from policies.train_choice import rule_theta

    s = ChoiceScorer(4, theta=np.random.default_rng(8).standard_normal(ChoiceScorer(4).size))
    rule = s.with_theta(rule_theta(s))
    f = np.random.default_rng(9).uniform(-1, 3, size=(50, len(FEATURES)))
    assert np.array_equal(rule.score(f), f[:, U] - f[:, V])
    assert np.array_equal(rule.unflat()[1], s.unflat()[1])  # the tanh layer's inputs kept for es-params all


def test_clone_fit_is_deterministic_and_learns_a_known_rule():
    rng = np.random.default_rng(5)
    teacher = _cost_utility_scorer()
    train, held = _synthetic_labels(rng, teacher, 600), _synthetic_labels(rng, teacher, 300)
    a, la = fit_clone(train, 4, 300, 0.05, 1e-4, seed=1)
    b, lb = fit_clone(train, 4, 300, 0.05, 1e-4, seed=1)
    assert np.array_equal(a.theta, b.theta) and la == lb
    assert la[-1] < la[0]
    assert agreement(a, held) >= 0.95


def test_tasks_are_seeded_and_disjoint():
    a = make_tasks(10000, 12, [5, 10], [0.1, 0.4], 0)
    assert a == make_tasks(10000, 12, [5, 10], [0.1, 0.4], 0)
    assert a != make_tasks(10000, 12, [5, 10], [0.1, 0.4], 1)
    assert [t.seed for t in a] == list(range(10000, 10012))
    assert {t.n_agents for t in a} <= {5, 10} and all(0.1 <= t.difficulty <= 0.4 for t in a)


def test_run_task_counts_choices_and_matches_recording():
    job = {"task": {"seed": 1104, "n_agents": 3, "difficulty": 0.2}, "preset": "small", "max_steps": 80, "hidden": 4}
    plain = run_task({**job, "theta": None})
    rec = run_task({**job, "theta": None, "record": True})
    assert plain["ticks"] == rec["ticks"] == 80
    assert rec["decisions"] == len(rec["labels"]) > 0
    assert plain["times"] == rec["times"] and len(plain["times"]) == 4
    known = [t for t in plain["times"] if t is not None]
    assert known == sorted(known)  # 50 % comes no later than 60 %, ...


def test_log_speedup_compares_the_same_world():
    from policies.train_choice import _log_speedup

    base = {7: {"task": {"seed": 7}, "times": [10, 20, 40, 80]}}
    faster = {"task": {"seed": 7}, "times": [5, 10, 20, 40]}
    never = {"task": {"seed": 7}, "times": [10, 20, 40, None]}
    assert _log_speedup([faster], base, 160, "t80")[0] == pytest.approx(np.log(2.0))
    assert _log_speedup([faster], base, 160, "thresholds")[0] == pytest.approx(np.log(2.0))
    assert _log_speedup([never], base, 160, "t80")[0] == pytest.approx(np.log(0.5))  # the limit stands in
    assert _log_speedup([never], base, 160, "thresholds")[0] == pytest.approx(np.log(0.5) / 4)


def _tiny_args(tmp_path, name: str):
    from policies.train_choice import ChoiceArgs

    return ChoiceArgs(out=str(tmp_path / name), agents=[3], pool=2, val_tasks=1, clone_tasks=1, clone_epochs=30,
                      generations=1, es_pairs=1, es_tasks=1, eval_every=1, max_steps=60, workers=0)


def test_same_seed_training_gives_identical_weights(tmp_path):
    from policies.train_choice import train

    a = train(_tiny_args(tmp_path, "a.json"), log=lambda s: None)
    b = train(_tiny_args(tmp_path, "b.json"), log=lambda s: None)
    assert a["theta"] == b["theta"] and a["theta_sha256"] == b["theta_sha256"]
    assert a["curve"] == b["curve"] and [r["generation"] for r in a["curve"]] == [0, 0, 1]
    assert [r["name"] for r in a["curve"]][:2] == ["clone", "cost-utility's rule (ES start)"]
    assert a["rl"]["transitions_run"] > 0 and a["rl"]["episodes_run"] == 2
    # what was kept says why, and its transitions are those of the kept generation
    assert a["rl"]["kept"] in [r["name"] for r in a["curve"]]
    assert a["rl"]["transitions"] == (0 if a["rl"]["kept_generation"] == 0 else a["rl"]["transitions_run"])
    assert (tmp_path / "a.png").stat().st_size > 0
    scorer, _ = load_scorer(tmp_path / "a.json")
    assert scorer.hidden == 4


@pytest.mark.parametrize("change,message", [
    ({"clone_tasks": 5}, "must not exceed pool"),
    ({"val_seeds": 10001}, "overlap"),
    ({"train_seeds": 5}, "results page"),
    ({"es_params": "half"}, "es-params"),
    ({"difficulty": [0.5, 0.1]}, "difficulty"),
])
def test_bad_training_arguments_are_refused(tmp_path, change, message):
    import dataclasses

    args = dataclasses.replace(_tiny_args(tmp_path, "x.json"), **change)
    with pytest.raises(ValueError, match=message):
        args.check()


def test_cli_refuses_bad_arguments_in_one_line(capsys):
    from swarm.cli import main

    assert main(["train", "choice", "--pool", "3", "--clone-tasks", "5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "clone-tasks (5) must not exceed pool (3)" in err[0]


def test_a_robot_alone_and_in_a_batch_of_20_picks_the_same_waypoint():
    """Real views of a 20-robot team (utility flying it) at several ticks: the shipped scorer's
    planner, asked for all 20 at once, picks for each robot what a fresh planner picks when
    asked for that robot alone."""
    from policies.choice_episodes import choice_path
    from sim.spawn import SpawnConfig

    def planner():
        return choice_controller(PRESET.world, PRESET.episode, scorer).planner

    scorer, _ = load_scorer(choice_path("small"))
    task = Task(1105, 20, 0.3)
    ctrl = make_controller("utility", PRESET.world, PRESET.episode)
    team = EmbeddedTeam(task_grid(PRESET, task), PRESET, 20, ctrl, LosslessCodec(), seed=task.seed,
                        spawn=SpawnConfig("anywhere"))
    checked = 0
    for tick in range(61):
        view = team.begin_tick()
        if tick in (20, 60):
            batch = planner()
            batch.reset(view.ids)
            together = batch.choose(view, np.ones(view.n, dtype=bool))
            for i in range(view.n):
                alone = planner()
                alone.reset(view.ids[i:i + 1])
                one = alone.choose(view.subset(np.array([i])), np.ones(1, dtype=bool))
                assert np.array_equal(one[0], together[i]), (tick, i)
                checked += 1
        accel, targets = ctrl.act(view)
        team.end_tick(accel, targets)
    assert checked == 40
