"""``swarm eval autoencoder``: metrics computed from the weights, matching the training record."""

import json

import numpy as np
import pytest

from policies.controllers import WEIGHTS_DIR
from policies.train_autoencoder import boundary_cells, metrics_of
from swarm.cli import main


def test_boundary_cells_of_a_hand_made_map():
    m = np.zeros((1, 5, 5), dtype=bool)
    m[0, 2, 2] = True
    b = boundary_cells(m)[0]
    want = np.zeros((5, 5), dtype=bool)
    want[1:4, 1:4] = True           # the cell and its 8 neighbours see both values
    np.testing.assert_array_equal(b, want)
    assert not boundary_cells(np.ones((1, 4, 4), dtype=bool)).any()


def test_edge_error_share():
    target = np.zeros((1, 6, 6), dtype=bool)
    target[0, :, :3] = True                      # a straight wall edge between columns 2 and 3
    pred = target.copy()
    pred[0, 0, 3] = True                         # wrong on the edge
    pred[0, 5, 0] = False                        # wrong away from it (column 0 is interior)
    m = metrics_of(pred, target)
    assert m["edge_error_share"] == pytest.approx(0.5)
    assert m["pixel_accuracy"] == pytest.approx(1 - 2 / 36)
    assert metrics_of(target, target)["edge_error_share"] == 0.0


def test_eval_autoencoder_recomputes_the_shipped_metrics(tmp_path, capsys):
    out = tmp_path / "ae.json"
    assert main(["eval", "autoencoder", "--weights", "small", "--out", str(out)]) == 0
    got = json.loads(out.read_text())["small"]
    recorded = json.loads((WEIGHTS_DIR / "ae_small.pt.json").read_text())["metrics"]
    for s in ("full", "partial_obstacles", "partial_explored"):
        assert got[s]["pixel_accuracy"] == pytest.approx(recorded[s]["pixel_accuracy"], abs=1e-4)
        assert got[s]["iou"] == pytest.approx(recorded[s]["iou"], abs=1e-3)
    assert "| small |" in capsys.readouterr().out


def test_eval_autoencoder_missing_file_is_one_line(tmp_path, capsys):
    assert main(["eval", "autoencoder", "--weights", str(tmp_path / "none.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert "none.pt" in err and len(err.splitlines()) == 1
