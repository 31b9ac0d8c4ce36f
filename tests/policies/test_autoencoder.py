"""The map autoencoder (paper Sec. 4, Table 2), its data and its training command."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from policies.ae_data import (
    AEDataset,
    DataSpec,
    GeneratedMaps,
    Mix,
    PackedPairPool,
    RandomWalkPartials,
    evaluation_sets,
)
from policies.autoencoder import MapAutoencoder, channel_plan
from policies.train_autoencoder import TrainArgs, train
from sim.config import AutoencoderConfig, get_preset

TINY = AutoencoderConfig(input_size=32, blocks=3, latent_dim=2048)


def blobs(n: int, s: int, rng: np.random.Generator) -> np.ndarray:
    yy, xx = np.mgrid[:s, :s]
    out = np.zeros((n, s, s), bool)
    for i in range(n):
        for _ in range(int(rng.integers(1, 4))):
            cy, cx = rng.uniform(0, s, 2)
            r = rng.uniform(s / 10, s / 4)
            out[i] |= (yy - cy) ** 2 + (xx - cx) ** 2 < r * r
    return out


@pytest.fixture(autouse=True)
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def test_channel_plans_follow_table_2():
    assert channel_plan(get_preset("paper").autoencoder) == [16, 32, 64, 128, 128, 128, 128]
    assert channel_plan(get_preset("small").autoencoder) == [16, 32, 64, 128, 32]  # five blocks, 32 x 8 x 8
    assert channel_plan(TINY) == [16, 32, 128]


@pytest.mark.parametrize(
    "cfg", [AutoencoderConfig(input_size=100, blocks=3), AutoencoderConfig(input_size=64, blocks=3, latent_dim=1000),
        AutoencoderConfig(blocks=0)]
)
def test_bad_config_is_rejected(cfg):
    with pytest.raises(ValueError):
        MapAutoencoder(cfg)


def test_paper_preset_layer_shapes_and_latent():
    torch.manual_seed(0)
    model = MapAutoencoder(get_preset("paper").autoencoder).eval()
    shapes = []
    hooks = [blk.register_forward_hook(lambda m, i, o: shapes.append(tuple(o.shape[1:]))) for blk in model.encoder]
    x = np.random.default_rng(0).random((2, 512, 512)) > 0.8
    with torch.no_grad():
        zt = model.encode_tensor(torch.from_numpy(x).float()[:, None])  # the module graph
    for h in hooks:
        h.remove()
    z = model.encode(x)  # the fused inference graph: the same latent
    np.testing.assert_allclose(z, zt.numpy(), atol=1e-4)
    assert shapes == [(16, 256, 256), (32, 128, 128), (64, 64, 64), (128, 32, 32), (128, 16, 16), (128, 8, 8), (128, 4, 4)]
    assert z.shape == (2, 2048) and z.dtype == np.float32
    assert np.all(np.abs(z) < 1.0)
    y = model.decode(z[:1])
    assert y.shape == (1, 512, 512) and y.min() >= 0.0 and y.max() <= 1.0


def test_small_preset_encoder_shape_range_determinism():
    torch.manual_seed(0)
    model = MapAutoencoder(get_preset("small").autoencoder)
    x = np.random.default_rng(1).random((3, 256, 256)) > 0.7
    z1 = model.encode(x)
    z2 = model.encode(x)
    assert z1.shape == (3, 2048)
    assert np.all(np.abs(z1) < 1.0)
    assert np.array_equal(z1, z2)  # eval mode, same input -> same bits
    single = np.concatenate([model.encode(x[i : i + 1]) for i in range(3)])
    np.testing.assert_allclose(single, z1, atol=1e-5)  # independent of the batch
    assert model.training  # encode() restores the mode it found


def test_tiny_model_learns_loss_falls():
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    model = MapAutoencoder(TINY)
    opt = torch.optim.Adam(model.parameters(), 3e-3)
    data = torch.from_numpy(blobs(256, 32, rng)).float()[:, None]
    losses = []
    for _ in range(60):
        x = data[torch.randint(0, 256, (32,))]
        loss = F.binary_cross_entropy_with_logits(model(x), x)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.25 * np.mean(losses[:5])
    test = blobs(64, 32, np.random.default_rng(1))
    pred = model.reconstruct(test) >= 0.5
    assert (pred == test).mean() > 0.95  # the decoder inverts the encoder
    assert (pred & test).sum() / (pred | test).sum() > 0.8


# --------------------------------------------------------------------------- data
def test_generated_maps_are_seeded_and_split_9_to_1(tmp_path):
    spec = DataSpec(size=32, count=40, seed=7, clearing_radius=8)
    a = GeneratedMaps.load_or_generate(spec, tmp_path)
    b = GeneratedMaps.load_or_generate(spec, tmp_path)  # from the cache
    assert len(list(tmp_path.iterdir())) == 1
    assert np.array_equal(a.packed, b.packed) and np.array_equal(a.difficulties, b.difficulties)
    assert a.test_idx.size == 4 and a.train_idx.size == 36
    assert not set(a.test_idx) & set(a.train_idx)
    assert np.all((a.difficulties >= 0.1) & (a.difficulties <= 0.4))
    m5, d5 = GeneratedMaps.generate_one(spec, 5)  # one map regenerates alone from (seed, i)
    assert np.array_equal(m5, a.map(5)) and d5 == a.difficulties[5]
    c = GeneratedMaps.generate(DataSpec(size=32, count=40, seed=8, clearing_radius=8))
    assert not np.array_equal(a.packed, c.packed)


def test_dataset_mixes_kinds_deterministically():
    spec = DataSpec(size=64, count=20, seed=3, clearing_radius=16)
    maps = GeneratedMaps.generate(spec)
    ds = AEDataset(maps, maps.train_idx, seed=3, mix=Mix(0.5))
    b1 = list(ds.batches(0, 6))
    b2 = list(ds.batches(0, 6))
    assert len(b1) == 3 and b1[0].shape == (6, 1, 64, 64) and b1[0].dtype == np.float32
    assert all(np.array_equal(x, y) for x, y in zip(b1, b2))
    assert not np.array_equal(b1[0], next(ds.batches(1, 6)))
    sets = evaluation_sets(maps, maps.test_idx, seed=3)
    assert set(sets) == {"full", "partial_obstacles", "partial_explored"}
    full, obs, exp = sets["full"], sets["partial_obstacles"], sets["partial_explored"]
    assert np.all(obs <= exp) and np.all(obs <= full)  # self obstacles: ground truth where sensed


def test_partial_sources_plug_in():
    rng = np.random.default_rng(0)
    ground = np.zeros((64, 64), bool)
    ground[0, :] = ground[-1, :] = ground[:, 0] = ground[:, -1] = True
    obs, exp = RandomWalkPartials(sensing_radius=10).sample(ground, rng)
    assert exp[32, 32] and obs.sum() <= ground.sum()
    from agents import bitmaps

    pool = PackedPairPool(bitmaps.pack(obs[None]), bitmaps.pack(exp[None]), 64)
    o2, e2 = pool.sample(ground, rng)
    assert np.array_equal(o2, obs) and np.array_equal(e2, exp)
    with pytest.raises(ValueError):
        PackedPairPool(bitmaps.pack(obs[None]), bitmaps.pack(exp[None, :32]), 64)


# --------------------------------------------------------------------------- training run
def _tiny_args(tmp_path, **kw) -> TrainArgs:
    base = dict(
        out=str(tmp_path / "ae.pt"), checkpoint_dir=str(tmp_path / "ckpt"), epochs=2, maps=40, batch=8,
        config=TINY, progress=False, cache_dir=str(tmp_path / "cache"), lr=3e-3,
    )
    base.update(kw)
    return TrainArgs(**base)


def test_training_writes_weights_and_metadata_and_resumes_exactly(tmp_path):
    from policies.latent_codec import load_autoencoder

    quiet = lambda s: None  # noqa: E731
    full = train(_tiny_args(tmp_path / "a"), log=quiet)
    assert full["epochs"] == 2 and full["data"]["seed"] == 20240 and full["data"]["count"] == 40
    assert set(full["metrics"]) == {"full", "partial_obstacles", "partial_explored"}
    meta = json.loads((tmp_path / "a" / "ae.pt.json").read_text())
    assert meta["torch"] == torch.__version__ and meta["config"]["input_size"] == 32
    assert 0.0 <= meta["metrics"]["full"]["pixel_accuracy"] <= 1.0

    cut = train(_tiny_args(tmp_path / "b", stop_after=1), log=quiet)
    assert cut["epochs"] == 1
    assert (tmp_path / "b" / "ckpt" / "last.pt").exists()
    resumed = train(_tiny_args(tmp_path / "b", epochs=2, resume=True), log=quiet)
    assert resumed["epochs"] == 2
    ma = load_autoencoder(tmp_path / "a" / "ae.pt")
    mb = load_autoencoder(tmp_path / "b" / "ae.pt")
    for (ka, va), (kb, vb) in zip(ma.state_dict().items(), mb.state_dict().items()):
        assert ka == kb and torch.equal(va, vb), ka  # 1 + 1 epochs == 2 epochs, bit for bit
    assert resumed["metrics"] == full["metrics"]


def test_resume_refuses_missing_or_foreign_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train(_tiny_args(tmp_path, resume=True), log=lambda s: None)
    train(_tiny_args(tmp_path, epochs=1), log=lambda s: None)
    other = AutoencoderConfig(input_size=32, blocks=2, latent_dim=2048)
    with pytest.raises(ValueError, match="config"):
        train(_tiny_args(tmp_path, resume=True, config=other), log=lambda s: None)


def test_resume_accepts_a_checkpoint_from_before_the_width_fields(tmp_path):
    """Checkpoints written before ``base_channels``/``max_channels`` existed hold a config
    without them: Table 2's widths, so they resume; other widths are refused."""
    import dataclasses

    import torch

    from policies.train_autoencoder import default_checkpoint_dir

    args = _tiny_args(tmp_path, epochs=1)
    train(args, log=lambda s: None)
    ckpt = (Path(args.checkpoint_dir) if args.checkpoint_dir else default_checkpoint_dir(Path(args.out))) / "last.pt"
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    state["config"] = {k: v for k, v in state["config"].items() if k not in ("base_channels", "max_channels")}
    torch.save(state, ckpt)
    meta = train(dataclasses.replace(args, epochs=2, resume=True), log=lambda s: None)
    assert meta["epochs"] == 2
    wide = dataclasses.replace(args.config, base_channels=8)
    with pytest.raises(ValueError, match="config"):
        train(dataclasses.replace(args, epochs=3, resume=True, config=wide), log=lambda s: None)


def test_cli_bad_arguments_are_one_line_usage_errors(capsys):
    from swarm.cli import main

    for argv in (
        ["train", "autoencoder", "--preset", "huge", "--out", "x.pt"],
        ["train", "autoencoder", "--epochs", "0", "--out", "x.pt"],
        ["train", "autoencoder", "--out", "weights.bin"],
        ["train", "autoencoder", "--full-share", "2", "--out", "x.pt"],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("swarm train: error:") and "\n" not in err


def test_partial_pool_plugs_into_training_and_evaluation(tmp_path, monkeypatch):
    from agents import bitmaps
    from policies.train_autoencoder import evaluate_weights

    monkeypatch.setenv("SWARM_CACHE_DIR", str(tmp_path / "cache"))
    rng = np.random.default_rng(0)
    exp = blobs(10, 32, rng)
    obs = exp & blobs(10, 32, rng)
    np.savez(tmp_path / "pool.npz", obstacles=bitmaps.pack(obs), explored=bitmaps.pack(exp))
    meta = train(_tiny_args(tmp_path, epochs=1, partial_pool=str(tmp_path / "pool.npz")), log=lambda s: None)
    assert meta["data"]["partial_maps"] == "pool"
    pool = PackedPairPool.load(tmp_path / "pool.npz", 32)
    m = evaluate_weights(tmp_path / "ae.pt", partials=pool)
    assert set(m) == {"full", "partial_obstacles", "partial_explored"}
    assert m["full"]["count"] == 4  # the split recorded in ae.pt.json


def test_dice_edge_weight_augment_and_batchnorm_recalibration_are_recorded_and_deterministic(tmp_path):
    quiet = lambda s: None  # noqa: E731
    kw = dict(dice=1.0, edge_weight=2.0, augment=True, bn_batches=3)
    a = train(_tiny_args(tmp_path / "a", **kw), log=quiet)
    b = train(_tiny_args(tmp_path / "b", **kw), log=quiet)
    assert a["metrics"] == b["metrics"]          # the augmentation draws are seeded
    assert a["bn_batches"] == 3 and a["metrics_before_bn_recalibration"] is not None
    assert "soft Dice" in a["loss"] and "edge cells x3" in a["loss"] and "dihedral" in a["loss"]
    plain = train(_tiny_args(tmp_path / "c", dice=1.0, edge_weight=2.0, augment=True), log=quiet)
    assert plain["metrics_before_bn_recalibration"] is None
    assert plain["metrics_fp32"] == a["metrics_before_bn_recalibration"]  # same weights before the re-estimate


def test_reconstruction_loss_terms():
    from policies.train_autoencoder import dihedral, edge_mask, reconstruction_loss

    t = torch.zeros(1, 1, 4, 4)
    t[0, 0, :, :2] = 1.0
    logits = torch.zeros(1, 1, 4, 4)             # p = 0.5 everywhere
    bce = reconstruction_loss(logits, t)
    assert bce.item() == pytest.approx(math.log(2.0))
    # Dice with p = 0.5: 1 - (2 * 4 + 1) / (8 + 8 + 1)
    assert reconstruction_loss(logits, t, dice=1.0).item() == pytest.approx(math.log(2.0) + 1 - 9 / 17)
    np.testing.assert_array_equal(edge_mask(t)[0, 0].numpy(), np.tile([0, 1, 1, 0], (4, 1)))
    # edge cells (half of them) weigh 1 + 2: mean weight 2
    assert reconstruction_loss(logits, t, edge_weight=2.0).item() == pytest.approx(2 * math.log(2.0))
    x = torch.arange(16.0).reshape(1, 1, 4, 4)
    seen = {tuple(dihedral(x, k).flatten().tolist()) for k in range(8)}
    assert len(seen) == 8                          # the 8 symmetries of the square, all distinct
