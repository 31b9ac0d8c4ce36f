"""The latent map codec for the radio (paper Sec. 5 / 7.3) and the shipped-weights loader.

:class:`LatentCodec` implements :class:`agents.types.MapCodec`: a robot's packed self maps
``(n, H, Wq) uint64`` become one latent vector each, and back.

**Any map shape.**  The autoencoder takes ``S x S`` (``S`` = the model's input size).  A map
of another shape ``(H, W)`` is padded at the bottom / right to the square ``P = max(H, W)``
with 0 ("unknown / free", what an unsensed cell holds in a self map), then area-resized to
``S`` (block mean when ``P`` is a multiple of ``S``, ``adaptive_avg_pool2d`` otherwise; an
upscale when ``P < S`` is nearest-neighbour).  Decoding reverses it: the ``S x S``
probabilities are bilinearly resized to ``P``, cropped to ``(H, W)`` and thresholded at 0.5.
Maps of the model's own size (the presets) skip both steps.

**Payloads** (one ``np.ndarray`` per map, the radio's :data:`agents.types.Payload`):

- ``float32``: the latent itself, shape ``(D,)`` float32 (D = 2048: 8 KiB);
- ``float16``: ``(D,)`` float16 (4 KiB);
- ``int8``: ``(D + 4,)`` int8 (2 KiB + 4 B): ``q = round(z / s)`` with the per-vector scale
  ``s = max|z| / 127`` (0 -> 1), and the scale's 4 little-endian float32 bytes appended as
  the last four int8 elements.  Dequantised ``z' = q * s``; error <= s / 2 <= 1/254.

**Noise** (paper Sec. 7.3: ``o <- o + N(0, sigma^2)`` on the encoded vector).  The radio adds
Gaussian noise to float ndarray payloads only; float16/float32 payloads are therefore noised
like the paper's, and their decoder accepts any real float dtype back (a radio adding float64
noise upcasts them).  An int8 payload is integers on the wire, so the float-noise radio leaves
it alone: use float32/float16 for the noise test, or :meth:`LatentCodec.noisy`, which adds the
noise to the dequantised vector and re-quantises with the sender's scale.

**Validation.**  :meth:`LatentCodec.decode` raises ValueError naming the problem and the
payload's index: not an ndarray, wrong shape, wrong dtype, NaN / inf values, a bad int8 scale.

**Soft decoding.**  :meth:`decode_soft` returns the decoder's probabilities instead of
thresholded maps; the minds use it for neighbours' obstacle maps (``MindConfig.soft_fusion``,
paper Sec. 5: the fused intermediate maps are floating point, which is what lets ``beta``
weigh uncertain neighbours against the robot's own observation).

**Decode once.**  With a noiseless radio every receiver of a sender's message gets the same
bytes: :meth:`decode` decodes each distinct payload (dtype + bytes) once per call and keeps
the last ``cache_size`` results, so a tick's receivers share one decode; call
:meth:`clear_cache` at a tick boundary if memory matters (``agents.codec.DecodeCache`` can
wrap it too).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from agents import bitmaps
from agents.types import Payload
from sim.config import PRESETS, get_preset

from .autoencoder import MapAutoencoder, config_from_dict, config_to_dict

__all__ = ["LatentCodec", "load_autoencoder", "weights_path", "WEIGHTS_DIR", "DTYPES"]

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DTYPES = ("float32", "float16", "int8")
_SCALE_BYTES = 4


def weights_path(preset: str) -> Path:
    """Where the shipped weights of ``preset`` live: ``policies/weights/ae_<preset>.pt``."""
    return WEIGHTS_DIR / f"ae_{preset}.pt"


def load_autoencoder(preset_name_or_path: str | Path) -> MapAutoencoder:
    """The trained autoencoder of a preset (``"small"``, ``"paper"``) or from a weights file.

    Raises FileNotFoundError (with the path and the command that trains it) when the file is
    missing, ValueError when it is not autoencoder weights or does not match the preset's
    config.  Never falls back to random weights.
    """
    name = str(preset_name_or_path)
    preset = name if name in PRESETS else None
    path = weights_path(name) if preset else Path(name)
    if not path.exists():
        p = preset or "small|paper"
        hint = f"train them with: swarm train autoencoder --preset {p} --out {path}"
        if preset is None and not name.endswith(".pt"):
            known = ", ".join(sorted(PRESETS))
            raise FileNotFoundError(f"{name!r} is neither a preset ({known}) nor an existing weights file")
        raise FileNotFoundError(f"no autoencoder weights at {path}; {hint}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise ValueError(f"{path} is not readable autoencoder weights ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict) or obj.get("format") != "swarm-ae/1" or "state_dict" not in obj or "config" not in obj:
        raise ValueError(f"{path} is not a swarm autoencoder weights file (format swarm-ae/1)")
    cfg = config_from_dict(obj["config"])
    if preset is not None:
        want = get_preset(preset).autoencoder
        if config_to_dict(want) != config_to_dict(cfg):
            raise ValueError(
                f"{path} holds an autoencoder with config {config_to_dict(cfg)}, but preset {preset!r} needs "
                f"{config_to_dict(want)}; retrain with: swarm train autoencoder --preset {preset} --out {path}"
            )
    model = MapAutoencoder(cfg)
    sd = {k: v.float() if v.is_floating_point() else v for k, v in obj["state_dict"].items()}
    try:
        model.load_state_dict(sd, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{path} does not match the autoencoder architecture: {first}") from None
    return model.eval()


class LatentCodec:
    """Self maps <-> autoencoder latents on the radio (see the module docstring).

    ``name`` is ``"latent"`` for float32 payloads, ``"latent-float16"`` / ``"latent-int8"``
    otherwise, so a receiver can tell which decoder a message needs.
    """

    def __init__(self, model: MapAutoencoder, dtype: str = "float32", cache_size: int = 256, batch_size: int = 32) -> None:
        if dtype not in DTYPES:
            raise ValueError(f"latent dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
        self.model = model.eval()
        self.dtype = dtype
        self.name = "latent" if dtype == "float32" else f"latent-{dtype}"
        self.size = int(model.input_size)
        self.latent_dim = int(model.latent_dim)
        self.batch_size = int(batch_size)
        self.cache_size = int(cache_size)
        self._cache: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self._soft_cache: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self.decoded_count = 0
        """How many latents went through the decoder network (cache hits excluded)."""

    # ------------------------------------------------------------------ geometry
    def to_model_input(self, maps: np.ndarray) -> np.ndarray:
        """Bool/float ``(n, H, W)`` -> float32 ``(n, S, S)`` (pad to square with 0, area-resize)."""
        x = np.asarray(maps, dtype=np.float32)
        n, h, w = x.shape
        s = self.size
        if (h, w) == (s, s):
            return x
        p = max(h, w)
        if (h, w) != (p, p):
            sq = np.zeros((n, p, p), dtype=np.float32)
            sq[:, :h, :w] = x
            x = sq
        if p % s == 0:
            k = p // s
            return x.reshape(n, s, k, s, k).mean(axis=(2, 4), dtype=np.float32)
        t = torch.from_numpy(x)[:, None]
        if p > s:
            t = F.adaptive_avg_pool2d(t, s)
        else:
            t = F.interpolate(t, size=(s, s), mode="nearest")
        return t[:, 0].numpy()

    def probabilities_at(self, probs: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """Probabilities ``(n, S, S)`` -> float32 ``(n, H, W)`` (bilinear to the padded square, crop)."""
        h, w = shape
        s = self.size
        if (h, w) != (s, s):
            p = max(h, w)
            t = torch.from_numpy(np.ascontiguousarray(probs, dtype=np.float32))[:, None]
            t = F.interpolate(t, size=(p, p), mode="bilinear", align_corners=False)
            probs = t[:, 0, :h, :w].numpy()
        return np.clip(np.asarray(probs, dtype=np.float32), 0.0, 1.0)

    def from_model_output(self, probs: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """Probabilities ``(n, S, S)`` -> bool ``(n, H, W)`` (:meth:`probabilities_at`, >= 0.5)."""
        return self.probabilities_at(probs, shape) >= 0.5

    # ------------------------------------------------------------------ payloads
    def _to_payload(self, z: np.ndarray) -> np.ndarray:
        if self.dtype == "float32":
            return np.ascontiguousarray(z, dtype=np.float32)
        if self.dtype == "float16":
            return z.astype(np.float16)
        m = float(np.max(np.abs(z))) if z.size else 0.0
        scale = np.float32(m / 127.0 if m > 0 else 1.0)
        q = np.clip(np.rint(z / scale), -127, 127).astype(np.int8)
        return np.concatenate([q, np.frombuffer(np.array([scale], dtype="<f4").tobytes(), dtype=np.int8)])

    def latent_of(self, payload: Payload, index: int = 0) -> np.ndarray:
        """Validated float32 ``(D,)`` latent of one payload; ValueError naming the problem."""
        where = f"latent payload {index}"
        if not isinstance(payload, np.ndarray):
            raise ValueError(f"{where}: expected a numpy array, got {type(payload).__name__}")
        d = self.latent_dim
        if self.dtype == "int8":
            if payload.dtype != np.int8:
                raise ValueError(f"{where}: expected dtype int8, got {payload.dtype}")
            if payload.shape != (d + _SCALE_BYTES,):
                raise ValueError(f"{where}: expected shape ({d + _SCALE_BYTES},) (int8 latent + float32 scale), got {payload.shape}")
            scale = float(np.frombuffer(np.ascontiguousarray(payload[d:]).tobytes(), dtype="<f4")[0])
            # Latents are tanh outputs (|z| < 1), so an honest sender's scale is <= 1/127;
            # allowing up to 1 leaves room for noise and refuses scales that overflow.
            if not np.isfinite(scale) or not 0 < scale <= 1.0:
                raise ValueError(f"{where}: int8 scale must be finite and in (0, 1], got {scale}")
            return payload[:d].astype(np.float32) * np.float32(scale)
        if payload.dtype.kind != "f":
            raise ValueError(f"{where}: expected a float latent ({self.dtype}), got dtype {payload.dtype}")
        if payload.shape != (d,):
            raise ValueError(f"{where}: expected shape ({d},), got {payload.shape}")
        z = payload.astype(np.float32)
        if not np.all(np.isfinite(z)):
            bad = "NaN" if np.isnan(z).any() else "inf"
            raise ValueError(f"{where}: latent holds {bad} values ({int((~np.isfinite(z)).sum())} of {d})")
        return z

    def noisy(self, payload: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
        """The payload with N(0, sigma^2) added to each latent element (sender's dtype kept;
        int8: to the dequantised values, re-quantised with the sender's scale)."""
        if sigma <= 0:
            return payload
        if self.dtype == "int8":
            d = self.latent_dim
            z = self.latent_of(payload)
            scale = np.frombuffer(np.ascontiguousarray(payload[d:]).tobytes(), dtype="<f4")[0]
            q = np.clip(np.rint((z + rng.normal(0.0, sigma, d)) / scale), -127, 127).astype(np.int8)
            return np.concatenate([q, payload[d:]])
        return (payload.astype(np.float64) + rng.normal(0.0, sigma, payload.shape)).astype(payload.dtype)

    # ------------------------------------------------------------------ MapCodec
    def encode_maps(self, maps: np.ndarray) -> np.ndarray:
        """Bool ``(n, H, W)`` -> float32 latents ``(n, D)`` (no payload conversion)."""
        return self.model.encode(self.to_model_input(maps), self.batch_size)

    def encode(self, packed: np.ndarray, shape: tuple[int, int]) -> list[Payload]:
        """Packed ``(n, H, Wq)`` uint64 self maps -> n payloads (see the module docstring)."""
        h, w = (int(v) for v in shape)
        packed = np.asarray(packed)
        if packed.ndim != 3 or packed.shape[1:] != (h, bitmaps.words_per_row(w)):
            raise ValueError(f"packed maps of shape {packed.shape} do not hold {h}x{w} maps")
        if packed.shape[0] == 0:
            return []
        z = self.encode_maps(bitmaps.unpack(packed, w))
        return [self._to_payload(z[i]) for i in range(z.shape[0])]

    def decode_latents(self, latents: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """Float latents ``(n, D)`` -> bool maps ``(n, H, W)`` (no validation, no cache)."""
        self.decoded_count += int(latents.shape[0])
        probs = self.model.decode(np.asarray(latents, dtype=np.float32), self.batch_size)
        return self.from_model_output(probs, shape)

    @staticmethod
    def _key(p: np.ndarray) -> bytes:
        return p.dtype.str.encode() + b"|" + np.ascontiguousarray(p).tobytes()

    @staticmethod
    def _lookup(cache: OrderedDict[bytes, np.ndarray], keys: list[bytes], zs: list[np.ndarray], decode,
                keep: int) -> list[np.ndarray]:
        """The cached result of each key, ``decode(latents)`` -> one result per latent for the
        keys not cached yet (each once, in one batch); keeps the ``keep`` most recent, at least
        this call's."""
        todo: dict[bytes, int] = {}
        for k, key in enumerate(keys):
            if key not in cache and key not in todo:
                todo[key] = k
        if todo:
            for key, result in zip(todo, decode(np.stack([zs[k] for k in todo.values()]))):
                cache[key] = result
        out = [cache[key] for key in keys]
        for key in keys:
            cache.move_to_end(key)
        while len(cache) > max(keep, len(set(keys))):
            cache.popitem(last=False)
        return out

    def decode(self, payloads: Sequence[Payload], shape: tuple[int, int]) -> np.ndarray:
        """n payloads -> ``(n, H, Wq)`` uint64 packed maps; every payload is validated first
        (ValueError), identical payloads are decoded once, in one batch."""
        h, w = (int(v) for v in shape)
        zs = [self.latent_of(p, i) for i, p in enumerate(payloads)]
        if not zs:
            return np.empty((0, h, bitmaps.words_per_row(w)), dtype=np.uint64)
        keys = [self._key(p) + f"|{h}x{w}".encode() for p in payloads]  # type: ignore[arg-type]
        got = self._lookup(self._cache, keys, zs, lambda z: bitmaps.pack(self.decode_latents(z, (h, w))), self.cache_size)
        return np.stack(got)

    def decode_soft(self, payloads: Sequence[Payload], shape: tuple[int, int]) -> np.ndarray:
        """n payloads -> float32 ``(n, H, W)`` obstacle/exploration *probabilities* (the
        decoder's sigmoid output, resized like :meth:`decode`), for the soft fusion of
        :func:`agents.fusion.fuse_soft`.  Validated like :meth:`decode` (ValueError); identical
        payloads are decoded once and kept (at most ``cache_size`` maps and 128 MiB), so minds
        that share this codec and hear the same bytes share the decode."""
        h, w = (int(v) for v in shape)
        zs = [self.latent_of(p, i) for i, p in enumerate(payloads)]
        if not zs:
            return np.empty((0, h, w), dtype=np.float32)
        keys = [self._key(p) + f"|soft|{h}x{w}".encode() for p in payloads]  # type: ignore[arg-type]

        def soft(z: np.ndarray) -> np.ndarray:
            self.decoded_count += len(z)
            return self.probabilities_at(self.model.decode(z, self.batch_size), (h, w))

        # bounded in bytes too (float maps are 32x a packed one)
        keep = min(self.cache_size, (128 << 20) // max(1, 4 * h * w))
        return np.stack(self._lookup(self._soft_cache, keys, zs, soft, keep))

    def clear_cache(self) -> None:
        self._cache.clear()
        self._soft_cache.clear()

    def payload_nbytes(self) -> int:
        """Bytes of one payload on the radio."""
        return {"float32": 4 * self.latent_dim, "float16": 2 * self.latent_dim, "int8": self.latent_dim + _SCALE_BYTES}[self.dtype]
