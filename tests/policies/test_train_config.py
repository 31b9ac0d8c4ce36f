"""Training configs: the shipped files reproduce their weights' metadata; bad files fail in one line."""

import dataclasses
import json
from pathlib import Path

import pytest

from policies.controllers import WEIGHTS_DIR
from sim.config import get_preset
from swarm.cli import _expand, build_parser, main

CONFIGS = Path(__file__).resolve().parents[2] / "policies" / "configs"


def _namespace(argv):
    parser = build_parser()
    return parser.parse_args(_expand(argv))


@pytest.mark.parametrize("task,name", [("navigation", "nav"), ("exploration", "expl")])
def test_config_reproduces_the_shipped_policy_arguments(task, name):
    from policies.sac.cli import args_from_namespace

    ns = _namespace(["train", task, "--config", str(CONFIGS / f"{name}_small.toml")])
    args = dataclasses.asdict(args_from_namespace(ns, task))
    meta = json.loads((WEIGHTS_DIR / f"{name}_small.json").read_text())["args"]
    # where the file goes and whether a progress bar is drawn do not change the weights
    differ = {k: (args.get(k), v) for k, v in meta.items()
              if k not in ("out", "progress") and (list(args[k]) if isinstance(args.get(k), tuple) else args.get(k)) != v}
    assert differ == {}
    assert not args["out"].startswith("policies/weights")  # a rerun never overwrites the shipped file


def _ae_args_and_meta(config: str, weights: str):
    from policies.train_autoencoder import args_from_namespace

    args = args_from_namespace(_namespace(["train", "autoencoder", "--config", str(CONFIGS / config)]))
    meta = json.loads((WEIGHTS_DIR / weights).read_text())
    got = {"epochs": args.epochs, "dice": args.dice, "edge_weight": args.edge_weight, "augment": args.augment,
           "bn_batches": args.bn_batches, "batch": args.batch, "lr": args.lr, "seed": args.seed,
           "threads": args.threads, "data_seed": args.data_seed, "maps": args.maps, "full_share": args.full_share}
    want = {"epochs": meta["epochs"], "dice": meta.get("dice", 0.0), "edge_weight": meta.get("edge_weight", 0.0),
            "augment": meta.get("augment", False), "bn_batches": meta.get("bn_batches", 0), "batch": meta["batch"],
            "lr": meta["lr"], "seed": meta["seed"], "threads": meta["threads"], "data_seed": meta["data"]["seed"],
            "maps": meta["data"]["count"], "full_share": meta["data"]["full_share"]}
    return args, meta, got, want


def test_config_reproduces_the_shipped_autoencoder_arguments():
    args, meta, got, want = _ae_args_and_meta("ae_small.toml", "ae_small.pt.json")
    assert got == want
    assert args.config is None  # the preset's own architecture, which is the one the file holds
    assert dataclasses.asdict(get_preset("small").autoencoder) == meta["config"]


def test_config_reproduces_the_six_block_autoencoder_arguments():
    args, meta, got, want = _ae_args_and_meta("ae_small_b6.toml", "ae_small_b6.pt.json")
    assert got == want
    assert args.config is not None and args.config.blocks == meta["config"]["blocks"] == 6


def test_typed_flags_override_the_config(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('preset = "small"\nout = "runs/x.pt"\nepochs = 7\naugment = true\n')
    ns = _namespace(["train", "autoencoder", "--epochs", "3", "--config", str(cfg)])
    assert ns.epochs == 3 and ns.out == "runs/x.pt" and ns.augment is True
    ns = _namespace(["train", "autoencoder", f"--config={cfg}"])
    assert ns.epochs == 7


@pytest.mark.parametrize("text,message", [
    ("epochz = 3\n", "unknown key 'epochz'"),
    ("augment = 1\n", "switch"),
    ("epochs = true\n", "takes a value"),
    ("[epochs]\nx = 1\n", "is a table"),
    ("epochs = \n", "not a readable TOML file"),
])
def test_bad_config_is_one_line_error(tmp_path, capsys, text, message):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    assert main(["train", "autoencoder", "--config", str(cfg), "--out", "x.pt"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and str(cfg) in err


def test_missing_config_file(tmp_path, capsys):
    assert main(["train", "navigation", "--config", str(tmp_path / "none.toml")]) == 2
    assert "no file" in capsys.readouterr().err


def test_config_reproduces_the_shipped_choice_policy_arguments():
    from policies.choice_cli import args_from_namespace

    args = dataclasses.asdict(args_from_namespace(_namespace(["train", "choice", "--config", str(CONFIGS / "choice_small.toml")])))
    meta = json.loads((WEIGHTS_DIR / "choice_small.json").read_text())["args"]
    differ = {k: (args.get(k), v) for k, v in meta.items() if k not in ("out", "workers") and args.get(k) != v}
    assert differ == {}
    assert set(args) == set(meta)
    assert not args["out"].startswith("policies/weights")
