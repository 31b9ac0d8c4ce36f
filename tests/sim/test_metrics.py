import json

import numpy as np
import pytest

from sim.metrics import (
    EpisodeRecorder,
    collective_explored,
    coverage,
    curve_area,
    map_accuracy,
    overlap_ratio,
    time_to_fraction,
)


def test_coverage_and_collective():
    e = np.zeros((2, 2, 4), dtype=bool)
    e[0, 0, :2] = True
    e[1, 0, 1:3] = True
    u = collective_explored(e)
    assert u.tolist() == [[True, True, True, False], [False] * 4]
    assert coverage(u) == 3 / 8
    assert coverage(np.ones((3, 3), bool)) == 1.0


def test_map_accuracy_formula():
    g = np.array([[1, 0], [0, 1]], dtype=bool)
    o = np.array([[1, 1], [0, 0]], dtype=bool)
    e = np.array([[1, 1], [1, 0]], dtype=bool)
    # explored: (0,0) agree, (0,1) wrong, (1,0) agree; (1,1) unexplored does not count
    assert map_accuracy(g, o, e) == pytest.approx(2 / 3)
    assert map_accuracy(g, g, np.ones_like(g)) == 1.0
    assert map_accuracy(g, o, np.zeros_like(g)) == 1.0


def test_time_to_fraction():
    curve = np.array([0.1, 0.5, 0.79, 0.8, 0.85, 0.95])
    assert time_to_fraction(curve, 0.8, 0.1) == pytest.approx(0.3)
    assert time_to_fraction(curve, 0.9, 0.1) == pytest.approx(0.5)
    assert time_to_fraction(curve, 0.1, 0.1) == 0.0
    assert time_to_fraction(curve, 0.99, 0.1) is None
    assert time_to_fraction(np.array([]), 0.5, 0.1) is None


def test_curve_area():
    dt = 0.5
    assert curve_area(np.array([0.0, 1.0]), dt) == pytest.approx(0.5)
    assert curve_area(np.array([0.2, 0.2, 0.2]), dt) == pytest.approx(0.2)
    # horizon 1.5 s: 0..0.5 s ramp (area 0.25), then 1.0 held for 1 s -> (0.25 + 1) / 1.5
    assert curve_area(np.array([0.0, 1.0]), dt, horizon_s=1.5) == pytest.approx(1.25 / 1.5)
    # shorter horizon cuts: ramp 0 -> 1 over 1 s, cut at 0.5 s -> mean 0.25
    assert curve_area(np.array([0.0, 0.5, 1.0]), dt, horizon_s=0.5) == pytest.approx(0.25)
    assert curve_area(np.array([0.4]), dt) == 0.4
    assert curve_area(np.array([]), dt) == 0.0


def test_overlap_ratio():
    e = np.zeros((3, 2, 2), dtype=bool)
    assert overlap_ratio(e) == 1.0
    e[0, 0, 0] = e[1, 0, 1] = True
    assert overlap_ratio(e) == 1.0
    e[2, 0, :] = True
    assert overlap_ratio(e) == 2.0  # 4 robot-cells over a union of 2
    e[:] = True
    assert overlap_ratio(e) == 3.0


def test_episode_recorder_summary_is_json():
    rec = EpisodeRecorder(n_robots=2, dt=0.1)
    cov = [0.1, 0.5, 0.85, 0.92]
    for k, c in enumerate(cov):
        rec.record(
            c,
            moved=np.array([1.0, 0.5]),
            obstacle_hit=np.array([k == 1, False]),
            robot_hit=np.array([False, k == 2]),
            bytes_sent=np.array([100, 200]),
        )
    g = np.zeros((2, 2), dtype=bool)
    s = rec.summary(g, g, np.ones_like(g), np.ones((2, 2, 2), dtype=bool), include_curve=True)
    json.dumps(s)
    need = {
        "t80_s", "t90_s", "coverage", "distance_px", "steps", "collisions", "accuracy",
        "bytes_sent_per_robot_s", "curve_area", "overlap_ratio",
    }
    assert need <= set(s)
    assert s["t80_s"] == pytest.approx(0.2) and s["t90_s"] == pytest.approx(0.3)
    assert s["coverage"] == 0.92 and s["steps"] == 4
    assert s["distance_px"] == pytest.approx(6.0)
    assert s["collisions"] == 2 and s["collisions_obstacle"] == 1 and s["collisions_robot"] == 1
    assert s["accuracy"] == 1.0 and s["overlap_ratio"] == 2.0
    assert s["bytes_sent_per_robot_s"] == pytest.approx(1200 / (2 * 0.4))
    assert s["curve"] == cov
    for v in s.values():
        assert v is None or type(v) in (int, float, list)
    empty = EpisodeRecorder(3, 0.1).summary()
    json.dumps(empty)
    assert empty["t80_s"] is None and empty["accuracy"] is None and empty["steps"] == 0
