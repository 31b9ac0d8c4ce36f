"""Training configs: the shipped files reproduce their weights' metadata; bad files fail in one line."""

import dataclasses
import json
from pathlib import Path

import pytest

from policies.controllers import WEIGHTS_DIR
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
    differ = {k: (args.get(k), v) for k, v in meta.items()
              if k != "out" and (list(args[k]) if isinstance(args.get(k), tuple) else args.get(k)) != v}
    assert differ == {}
    assert not args["out"].startswith("policies/weights")  # a rerun never overwrites the shipped file


def test_config_reproduces_the_shipped_autoencoder_arguments():
    from policies.train_autoencoder import args_from_namespace

    ns = _namespace(["train", "autoencoder", "--config", str(CONFIGS / "ae_small.toml")])
    args = args_from_namespace(ns)
    meta = json.loads((WEIGHTS_DIR / "ae_small.pt.json").read_text())
    got = {"epochs": args.epochs, "batch": args.batch, "lr": args.lr, "seed": args.seed, "threads": args.threads,
           "data_seed": args.data_seed, "maps": args.maps, "full_share": args.full_share}
    want = {"epochs": meta["epochs"], "batch": meta["batch"], "lr": meta["lr"], "seed": meta["seed"],
            "threads": meta["threads"], "data_seed": meta["data"]["seed"], "maps": meta["data"]["count"],
            "full_share": meta["data"]["full_share"]}
    assert got == want
    assert args.config is None  # the preset's own architecture


def test_config_reproduces_the_five_block_autoencoder_arguments():
    from policies.train_autoencoder import args_from_namespace

    ns = _namespace(["train", "autoencoder", "--config", str(CONFIGS / "ae_small_b5.toml")])
    args = args_from_namespace(ns)
    meta = json.loads((WEIGHTS_DIR / "ae_small_b5.pt.json").read_text())
    assert args.config is not None and dataclasses.asdict(args.config) == meta["config"]
    got = {"epochs": args.epochs, "dice": args.dice, "edge_weight": args.edge_weight, "augment": args.augment,
           "bn_batches": args.bn_batches, "batch": args.batch, "lr": args.lr, "seed": args.seed,
           "data_seed": args.data_seed, "maps": args.maps}
    want = {"epochs": meta["epochs"], "dice": meta["dice"], "edge_weight": meta["edge_weight"], "augment": meta["augment"],
            "bn_batches": meta["bn_batches"], "batch": meta["batch"], "lr": meta["lr"], "seed": meta["seed"],
            "data_seed": meta["data"]["seed"], "maps": meta["data"]["count"]}
    assert got == want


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
