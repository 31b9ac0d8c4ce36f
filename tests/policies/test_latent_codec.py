"""The latent codec on the radio and the shipped-weights loader."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from agents import bitmaps
from agents.types import MapCodec
from policies import latent_codec
from policies.autoencoder import MapAutoencoder
from policies.latent_codec import LatentCodec, load_autoencoder
from policies.train_autoencoder import save_weights
from sim.config import AutoencoderConfig, get_preset

TINY = AutoencoderConfig(input_size=32, blocks=3, latent_dim=2048)
SHAPE = (32, 32)


def blobs(n: int, s: int, rng: np.random.Generator, h: int | None = None) -> np.ndarray:
    h = s if h is None else h
    yy, xx = np.mgrid[:h, :s]
    out = np.zeros((n, h, s), bool)
    for i in range(n):
        for _ in range(int(rng.integers(1, 4))):
            cy, cx = rng.uniform(0, h), rng.uniform(0, s)
            r = rng.uniform(min(h, s) / 10, min(h, s) / 4)
            out[i] |= (yy - cy) ** 2 + (xx - cx) ** 2 < r * r
    return out


@pytest.fixture(scope="module")
def model() -> MapAutoencoder:
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    m = MapAutoencoder(TINY)
    opt = torch.optim.Adam(m.parameters(), 3e-3)
    data = torch.from_numpy(blobs(256, 32, np.random.default_rng(0))).float()[:, None]
    for _ in range(80):
        x = data[torch.randint(0, 256, (32,))]
        loss = F.binary_cross_entropy_with_logits(m(x), x)
        opt.zero_grad()
        loss.backward()
        opt.step()
    torch.set_num_threads(old)
    return m.eval()


def _acc(a: np.ndarray, b: np.ndarray) -> float:
    return float((a == b).mean())


@pytest.mark.parametrize("dtype, nbytes", [("float32", 8192), ("float16", 4096), ("int8", 2052)])
def test_round_trip_on_trained_tiny_model(model, dtype, nbytes):
    codec = LatentCodec(model, dtype)
    assert isinstance(codec, MapCodec)
    maps = blobs(12, 32, np.random.default_rng(5))
    payloads = codec.encode(bitmaps.pack(maps), SHAPE)
    assert len(payloads) == 12
    p = payloads[0]
    assert isinstance(p, np.ndarray) and p.dtype == np.dtype(dtype) and p.nbytes == nbytes == codec.payload_nbytes()
    out = codec.decode(payloads, SHAPE)
    assert out.shape == (12, 32, 1) and out.dtype == np.uint64
    got = bitmaps.unpack(out, 32)
    assert _acc(got, maps) > 0.95
    ref = bitmaps.unpack(LatentCodec(model).decode(LatentCodec(model).encode(bitmaps.pack(maps), SHAPE), SHAPE), 32)
    assert _acc(got, ref) > 0.995  # quantised payloads decode (almost) like float32


def test_float32_payload_is_the_encoder_latent(model):
    codec = LatentCodec(model)
    maps = blobs(3, 32, np.random.default_rng(6))
    z = model.encode(maps)
    payloads = codec.encode(bitmaps.pack(maps), SHAPE)
    np.testing.assert_array_equal(np.stack(payloads), z)
    probs = model.decode(z)
    assert np.array_equal(bitmaps.unpack(codec.decode(payloads, SHAPE), 32), probs >= 0.5)  # threshold 0.5


@pytest.mark.parametrize(
    "payload, match",
    [
        (np.zeros(2047, np.float32), r"shape \(2048,\)"),
        (np.zeros((2, 1024), np.float32), r"shape \(2048,\)"),
        (np.zeros(2048, np.int32), "dtype int32"),
        (np.zeros(2048, bool), "dtype bool"),
        (np.full(2048, np.nan, np.float32), "NaN"),
        (np.r_[np.zeros(2047, np.float32), np.float32(np.inf)], "inf"),
        (b"\x00" * 8192, "numpy array"),
        ([0.0] * 2048, "numpy array"),
    ],
)
def test_bad_float_latents_are_rejected(model, payload, match):
    codec = LatentCodec(model)
    good = codec.encode(bitmaps.pack(blobs(1, 32, np.random.default_rng(1))), SHAPE)[0]
    with pytest.raises(ValueError, match=match) as err:
        codec.decode([good, payload], SHAPE)
    assert "payload 1" in str(err.value)


def test_bad_int8_latents_are_rejected(model):
    codec = LatentCodec(model, "int8")
    good = codec.encode(bitmaps.pack(blobs(1, 32, np.random.default_rng(1))), SHAPE)[0]
    with pytest.raises(ValueError, match="dtype int8"):
        codec.decode([good.astype(np.float32)], SHAPE)
    with pytest.raises(ValueError, match=r"shape \(2052,\)"):
        codec.decode([good[:2048]], SHAPE)
    for bad_scale in (np.nan, np.inf, -1.0, 0.0):
        p = good.copy()
        p[2048:] = np.frombuffer(np.array([bad_scale], "<f4").tobytes(), np.int8)
        with pytest.raises(ValueError, match="scale"):
            codec.decode([p], SHAPE)
    with pytest.raises(ValueError, match="dtype"):
        LatentCodec(model, "bfloat16")


def test_float_codec_accepts_upcast_noisy_payloads(model):
    codec = LatentCodec(model, "float16")
    p = codec.encode(bitmaps.pack(blobs(1, 32, np.random.default_rng(2))), SHAPE)[0]
    noisy64 = p.astype(np.float64) + np.random.default_rng(0).normal(0, 0.001, p.shape)  # what a float radio may hand over
    assert codec.decode([noisy64], SHAPE).shape == (1, 32, 1)


def test_identical_payloads_decode_once(model):
    codec = LatentCodec(model)
    maps = blobs(2, 32, np.random.default_rng(3))
    a, b = codec.encode(bitmaps.pack(maps), SHAPE)
    out = codec.decode([a, b, a.copy(), a, b.copy()], SHAPE)  # 5 receivers, 2 senders
    assert codec.decoded_count == 2
    assert np.array_equal(out[0], out[2]) and np.array_equal(out[1], out[4])
    codec.decode([a, b], SHAPE)  # the same tick, another batch of receivers
    assert codec.decoded_count == 2
    noisy = codec.noisy(a, 0.01, np.random.default_rng(0))
    codec.decode([noisy], SHAPE)  # different bytes: decoded
    assert codec.decoded_count == 3
    codec.clear_cache()
    codec.decode([a], SHAPE)
    assert codec.decoded_count == 4


def test_noise_only_when_asked(model):
    rng = np.random.default_rng(0)
    for dtype in ("float32", "float16", "int8"):
        codec = LatentCodec(model, dtype)
        p = codec.encode(bitmaps.pack(blobs(1, 32, np.random.default_rng(4))), SHAPE)[0]
        assert codec.noisy(p, 0.0, rng) is p
        n = codec.noisy(p, 0.05, rng)
        assert n.dtype == p.dtype and n.shape == p.shape and not np.array_equal(n, p)
        if dtype == "int8":
            assert np.array_equal(n[2048:], p[2048:])  # the sender's scale is kept
        err = codec.latent_of(n) - codec.latent_of(p)
        assert 0.02 < err.std() < 0.08


@pytest.mark.parametrize("shape", [(64, 64), (24, 40), (40, 24), (20, 20)])
def test_other_map_shapes_are_padded_and_resized(model, shape):
    codec = LatentCodec(model)
    h, w = shape
    rng = np.random.default_rng(7)
    maps = np.zeros((3, h, w), bool)
    maps[:, : h // 2, : w // 2] = True  # a large block survives the resize
    payloads = codec.encode(bitmaps.pack(maps), shape)
    assert payloads[0].shape == (2048,)
    got = bitmaps.unpack(codec.decode(payloads, shape), w)
    assert got.shape == (3, h, w)
    x = codec.to_model_input(maps)
    assert x.shape == (3, 32, 32) and x.min() >= 0 and x.max() <= 1
    assert rng is not None and _acc(got, maps) > 0.8


def test_encode_rejects_packed_of_wrong_shape(model):
    codec = LatentCodec(model)
    with pytest.raises(ValueError, match="do not hold"):
        codec.encode(np.zeros((2, 32, 2), np.uint64), SHAPE)
    assert codec.encode(np.zeros((0, 32, 1), np.uint64), SHAPE) == []
    assert codec.decode([], SHAPE).shape == (0, 32, 1)


# --------------------------------------------------------------------------- weights loader
def test_load_autoencoder_round_trip_and_fp16(tmp_path, model):
    path = tmp_path / "ae_tiny.pt"
    save_weights(model, path, "custom", half=False)
    m2 = load_autoencoder(path)
    x = blobs(4, 32, np.random.default_rng(8))
    np.testing.assert_array_equal(m2.encode(x), model.encode(x))
    save_weights(model, path, "custom", half=True)
    m3 = load_autoencoder(str(path))
    np.testing.assert_allclose(m3.encode(x), model.encode(x), atol=2e-2)


def test_load_autoencoder_missing_or_mismatched(tmp_path, model, monkeypatch):
    monkeypatch.setattr(latent_codec, "WEIGHTS_DIR", tmp_path)
    with pytest.raises(FileNotFoundError, match=r"ae_paper\.pt.*swarm train autoencoder --preset paper"):
        load_autoencoder("paper")
    with pytest.raises(FileNotFoundError, match="neither a preset"):
        load_autoencoder("huge")
    with pytest.raises(FileNotFoundError, match="nothere.pt"):
        load_autoencoder(tmp_path / "nothere.pt")
    save_weights(model, tmp_path / "ae_small.pt", "small", half=True)  # a 32 px model under the small name
    with pytest.raises(ValueError, match="preset 'small' needs"):
        load_autoencoder("small")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not readable"):
        load_autoencoder(tmp_path / "junk.pt")
    torch.save({"hello": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a swarm autoencoder"):
        load_autoencoder(tmp_path / "other.pt")
    obj = torch.load(tmp_path / "ae_small.pt", weights_only=True)
    obj["state_dict"].pop("encoder.0.0.weight")
    torch.save(obj, tmp_path / "broken.pt")
    with pytest.raises(ValueError, match="does not match"):
        load_autoencoder(tmp_path / "broken.pt")


def test_shipped_small_weights_load_if_present():
    path = latent_codec.weights_path("small")
    if not path.exists():
        pytest.skip(f"{path} not trained yet")
    m = load_autoencoder("small")
    assert m.input_size == get_preset("small").autoencoder.input_size and m.latent_dim == 2048
    assert path.stat().st_size < 20e6


def test_decode_soft_gives_the_probabilities_decode_thresholds(model):
    codec = LatentCodec(model)
    maps = blobs(3, 32, np.random.default_rng(9))
    payloads = codec.encode(bitmaps.pack(maps), SHAPE)
    probs = codec.decode_soft(payloads + [payloads[0].copy()], SHAPE)
    assert probs.shape == (4, 32, 32) and probs.dtype == np.float32
    assert probs.min() >= 0 and probs.max() <= 1 and np.array_equal(probs[0], probs[3])
    assert 0 < ((probs > 0.05) & (probs < 0.95)).mean() < 0.5  # real probabilities, not bits
    hard = bitmaps.unpack(LatentCodec(model).decode(payloads, SHAPE), 32)
    assert np.array_equal(probs[:3] >= 0.5, hard)
    with pytest.raises(ValueError, match="NaN"):
        codec.decode_soft([np.full(2048, np.nan, np.float32)], SHAPE)
    odd = codec.decode_soft(codec.encode(bitmaps.pack(blobs(1, 40, np.random.default_rng(1), h=24)), (24, 40)), (24, 40))
    assert odd.shape == (1, 24, 40)


def test_minds_fuse_soft_latents_and_beta_acts(model):
    """Two robots over the latent codec: the soft path runs and beta changes the fused map."""
    from agents.mind import Minds
    from agents.types import SensorPatches
    from sim.config import MindConfig

    rng = np.random.default_rng(2)
    world = blobs(1, 32, rng)[0]
    fused = {}
    for beta in (0.0, 1.0):
        for soft in (True, False):
            codec = LatentCodec(model)
            minds = Minds([0, 1, 2], 3, SHAPE, MindConfig(max_neighbours=2, trust=beta, soft_fusion=soft), codec)
            assert minds.soft == soft
            seen = np.ones((3, 32, 32), bool)
            minds.sense(SensorPatches(origin=np.zeros((3, 2), np.int64), sensed=seen, obstacles=np.broadcast_to(world, (3, 32, 32)).copy()))
            pos = np.array([[10.0, 10.0], [12.0, 10.0], [10.0, 12.0]])
            out = minds.share(0, pos, np.zeros((3, 2)), pos)
            minds.integrate(1, pos, [[out[1], out[2]], [out[0], out[2]], [out[0], out[1]]])
            fused[beta, soft] = minds.fused_obs.copy()
    # with soft neighbours, full trust in oneself (beta=1) keeps the robot's exact observation
    assert np.array_equal(bitmaps.unpack(fused[1.0, True], 32), np.broadcast_to(world, (3, 32, 32)))
    assert not np.array_equal(fused[0.0, True], fused[1.0, True])
