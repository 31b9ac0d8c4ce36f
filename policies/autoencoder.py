"""The map autoencoder of paper Sec. 4 / Table 2: occupancy grids <-> 2048-d latents.

Architecture (paper preset, Table 2 exactly)::

    input 1x512x512
    conv block 1..7 (stride 2)   16x256, 32x128, 64x64, 128x32, 128x16, 128x8, 128x4 (x side)
    flatten + tanh               2048  (the latent, in (-1, 1))
    unflatten                    128x4x4
    conv-transpose block 1..6    128x8, 128x16, 128x32, 64x64, 32x128, 16x256 (mirror image)
    conv-transpose block 7       1x512x512, then sigmoid

The ``small`` preset (256x256) uses five blocks with channels 16, 32, 64, 128 and a last
block of 32, ending at 32x8x8 = 2048: the paper's observation layout, with a wider spatial
bottleneck (each latent cell describes a 32x32 px patch).  With Table 2's six blocks at 256 px
(128x4x4) the obstacle edges blurred: held-out obstacle IoU 0.76 against 0.91 (docs/learning.md,
"Autoencoder").  In general the channels of block ``i`` are ``min(base * 2**i, max)`` (Table 2: base 16, max 128) and the last block has
``latent_dim / side**2`` channels, ``side = input_size / 2**blocks``; a config that does not
divide evenly is rejected with a ValueError (tests use e.g. a 32x32, 3-block, 2048-d model).

The block (the paper does not state it; ours):

- **kernel 4, stride 2, padding 1** for both ``Conv2d`` and ``ConvTranspose2d``: exactly halves
  / doubles the side, and with a kernel divisible by the stride each output pixel of a
  transposed conv receives the same number of kernel taps, so it avoids the checkerboard
  artefacts a 3x3 stride-2 transposed conv produces (Odena et al., 2016).  Thin one-pixel
  borders and small gaps are what matters on these maps.
- **BatchNorm2d** after every inner conv: the net is 14 layers deep and trained from scratch
  on a few thousand images in a CPU budget; batch norm lets Adam use a large learning rate
  and converge in tens of epochs.  At inference the model is in eval mode, so BN is a fixed
  per-channel affine map (encode is deterministic and independent of the batch).  GroupNorm
  would work too but is markedly slower on CPU with channels_last.
- **LeakyReLU(0.2)**: no dead units on sparse binary inputs (partial self maps are mostly 0).
- The last encoder conv is followed by a BatchNorm *without* affine parameters and then
  ``tanh`` (a latent in (-1, 1), as the paper says): a fixed unit scale keeps the latent in
  tanh's responsive range.  Without it (a plain conv into tanh) the encoder drove 70 % of
  the latent entries past |0.95| within five epochs on the small preset, i.e. it turned the
  latent into ~2048 bits, and the held-out obstacle IoU stalled near 0.35.
- The last decoder transposed conv has no norm and no activation: its output goes into
  ``sigmoid`` (an occupancy probability; training uses the logits with BCE for numerical
  stability).

Performance: the model converts itself to ``channels_last`` (measured ~1.7x faster on this
kind of CPU); :meth:`MapAutoencoder.encode` / :meth:`MapAutoencoder.decode` run under
``torch.inference_mode`` on a fused graph: each eval-mode BatchNorm is folded into the
preceding conv's weights and bias, kept until a parameter or buffer changes (torch's tensor
versions tell), and activations run in place.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from sim.config import AutoencoderConfig

__all__ = ["MapAutoencoder", "channel_plan", "config_to_dict", "config_from_dict"]

LEAK = 0.2


def channel_plan(cfg: AutoencoderConfig) -> list[int]:
    """Output channels of each encoder block for ``cfg`` (see the module docstring)."""
    size, blocks, latent = int(cfg.input_size), int(cfg.blocks), int(cfg.latent_dim)
    if blocks < 1:
        raise ValueError(f"autoencoder needs at least one block, got blocks={blocks}")
    if size % (2**blocks):
        raise ValueError(f"input_size {size} is not divisible by 2**blocks = {2**blocks}")
    side = size // 2**blocks
    if latent % (side * side):
        raise ValueError(
            f"latent_dim {latent} is not a multiple of the bottleneck area {side}x{side} "
            f"(input_size {size}, blocks {blocks})"
        )
    base, cap = int(cfg.base_channels), int(cfg.max_channels)
    if base < 1 or cap < base:
        raise ValueError(f"autoencoder widths need 1 <= base_channels <= max_channels, got {base}, {cap}")
    channels = [min(base * 2**i, cap) for i in range(blocks - 1)]
    channels.append(latent // (side * side))
    return channels


def config_to_dict(cfg: AutoencoderConfig) -> dict[str, Any]:
    return {k: int(v) for k, v in asdict(cfg).items()}


def config_from_dict(d: dict[str, Any]) -> AutoencoderConfig:
    return AutoencoderConfig(input_size=int(d["input_size"]), blocks=int(d["blocks"]), latent_dim=int(d["latent_dim"]),
                             base_channels=int(d.get("base_channels", 16)), max_channels=int(d.get("max_channels", 128)))


def _down(cin: int, cout: int, last: bool) -> nn.Sequential:
    conv = nn.Conv2d(cin, cout, kernel_size=4, stride=2, padding=1, bias=False)
    if last:  # fixed-scale normalisation before tanh: keeps the latent off tanh's flat tails
        return nn.Sequential(conv, nn.BatchNorm2d(cout, affine=False))
    return nn.Sequential(conv, nn.BatchNorm2d(cout), nn.LeakyReLU(LEAK, inplace=True))


def _up(cin: int, cout: int, last: bool) -> nn.Sequential:
    conv = nn.ConvTranspose2d(cin, cout, kernel_size=4, stride=2, padding=1, bias=last)
    if last:
        return nn.Sequential(conv)
    return nn.Sequential(conv, nn.BatchNorm2d(cout), nn.LeakyReLU(LEAK, inplace=True))


class MapAutoencoder(nn.Module):
    """Convolutional autoencoder ``(n, 1, S, S)`` in [0, 1] <-> ``(n, latent_dim)`` in (-1, 1).

    ``forward(x)`` returns decoder *logits* (for training with BCE-with-logits);
    :meth:`encode` / :meth:`decode` are the inference API on tensors or numpy arrays.
    """

    def __init__(self, cfg: AutoencoderConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.channels = channel_plan(cfg)
        self.input_size = int(cfg.input_size)
        self.latent_dim = int(cfg.latent_dim)
        self.bottleneck_side = self.input_size // 2 ** int(cfg.blocks)
        enc: list[nn.Module] = []
        cin = 1
        for i, cout in enumerate(self.channels):
            enc.append(_down(cin, cout, last=i == len(self.channels) - 1))
            cin = cout
        self.encoder = nn.Sequential(*enc)
        dec_out = list(reversed(self.channels[:-1])) + [1]
        dec: list[nn.Module] = []
        cin = self.channels[-1]
        for i, cout in enumerate(dec_out):
            dec.append(_up(cin, cout, last=i == len(dec_out) - 1))
            cin = cout
        self.decoder = nn.Sequential(*dec)
        self._init_weights()
        self.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # torch's overloads omit the documented to(memory_format=)
        self._fused_cache: dict[str, tuple[tuple, list]] = {}

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_normal_(m.weight, a=LEAK, nonlinearity="leaky_relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    # ----------------------------------------------------------------- training graph
    def encode_tensor(self, x: torch.Tensor) -> torch.Tensor:
        """``(n, 1, S, S)`` float -> ``(n, latent_dim)`` in (-1, 1) (keeps autograd)."""
        x = x.contiguous(memory_format=torch.channels_last)
        z = self.encoder(x)
        return torch.tanh(z.flatten(1))

    def decode_logits(self, z: torch.Tensor) -> torch.Tensor:
        """``(n, latent_dim)`` -> ``(n, 1, S, S)`` logits (keeps autograd)."""
        s = self.bottleneck_side
        h = z.reshape(z.shape[0], self.channels[-1], s, s).contiguous(memory_format=torch.channels_last)
        return self.decoder(h)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode_logits(self.encode_tensor(x))

    # ------------------------------------------------------- fused inference graph
    @staticmethod
    def _folded(blk: nn.Sequential, transposed: bool) -> tuple[torch.Tensor, torch.Tensor, bool]:
        """(weight, bias, has_activation) of a block with its eval-mode BatchNorm folded in."""
        conv = blk[0]
        assert isinstance(conv, (nn.Conv2d, nn.ConvTranspose2d))
        w, b = conv.weight, conv.bias
        out_dim = 1 if transposed else 0
        cout = w.shape[out_dim]
        if b is None:
            b = torch.zeros(cout, dtype=w.dtype)
        if len(blk) > 1:
            bn = blk[1]
            assert isinstance(bn, nn.BatchNorm2d) and bn.running_mean is not None and bn.running_var is not None
            scale = torch.rsqrt(bn.running_var + bn.eps)
            shift = -bn.running_mean * scale
            if bn.affine:
                scale, shift = scale * bn.weight, shift * bn.weight + bn.bias
            shape = [1] * w.ndim
            shape[out_dim] = cout
            w = w * scale.reshape(shape)
            b = b * scale + shift
        return w, b, len(blk) > 2

    def _fused_layers(self, part: str) -> list[tuple[torch.Tensor, torch.Tensor, bool]]:
        """The folded (weight, bias, activation) of each block of ``part`` ("encoder" or
        "decoder"), recomputed whenever a parameter or buffer changed since the last call
        (torch bumps a tensor's version on every in-place write: optimiser steps, BN running
        statistics, ``load_state_dict``), so the fused graph can never go stale."""
        seq = getattr(self, part)
        stamp = tuple((id(t), t._version) for t in list(seq.parameters()) + list(seq.buffers()))
        cached = self._fused_cache.get(part)
        if cached is None or cached[0] != stamp:
            with torch.no_grad():
                layers = [self._folded(blk, transposed=part == "decoder") for blk in seq]
            cached = (stamp, layers)
            self._fused_cache[part] = cached
        return cached[1]

    def _encode_fused(self, x: torch.Tensor) -> torch.Tensor:
        h = x.contiguous(memory_format=torch.channels_last)
        for w, b, act in self._fused_layers("encoder"):
            h = F.conv2d(h, w, b, stride=2, padding=1)
            if act:
                F.leaky_relu_(h, LEAK)
        return torch.tanh(h.flatten(1))

    def _decode_fused(self, z: torch.Tensor) -> torch.Tensor:
        s = self.bottleneck_side
        h = z.reshape(z.shape[0], self.channels[-1], s, s).contiguous(memory_format=torch.channels_last)
        for w, b, act in self._fused_layers("decoder"):
            h = F.conv_transpose2d(h, w, b, stride=2, padding=1)
            if act:
                F.leaky_relu_(h, LEAK)
        return torch.sigmoid_(h)

    # ---------------------------------------------------------------- inference API
    def _as_images(self, maps: Any) -> torch.Tensor:
        x = torch.as_tensor(np.asarray(maps) if not isinstance(maps, torch.Tensor) else maps)
        if x.dtype == torch.bool or x.dtype == torch.uint8:
            x = x.to(torch.float32)
        x = x.to(torch.float32)
        if x.ndim == 2:
            x = x[None]
        if x.ndim == 3:
            x = x[:, None]
        s = self.input_size
        if x.ndim != 4 or x.shape[1:] != (1, s, s):
            raise ValueError(f"expected maps of shape (n, {s}, {s}) or (n, 1, {s}, {s}), got {tuple(x.shape)}")
        return x

    def encode(self, maps: Any, batch_size: int = 64) -> np.ndarray:
        """Maps ``(n, S, S)`` (bool or float in [0, 1]) -> latents ``(n, latent_dim)`` float32."""
        x = self._as_images(maps)
        was_training = self.training
        self.eval()
        try:
            with torch.inference_mode():
                out = [self._encode_fused(x[i : i + batch_size]) for i in range(0, x.shape[0], batch_size)]
        finally:
            self.train(was_training)
        if not out:
            return np.zeros((0, self.latent_dim), dtype=np.float32)
        return torch.cat(out).numpy().astype(np.float32, copy=False)

    def decode(self, latents: Any, batch_size: int = 64) -> np.ndarray:
        """Latents ``(n, latent_dim)`` -> occupancy probabilities ``(n, S, S)`` float32."""
        z = torch.as_tensor(np.asarray(latents, dtype=np.float32) if not isinstance(latents, torch.Tensor) else latents)
        z = z.to(torch.float32)
        if z.ndim == 1:
            z = z[None]
        if z.ndim != 2 or z.shape[1] != self.latent_dim:
            raise ValueError(f"expected latents of shape (n, {self.latent_dim}), got {tuple(z.shape)}")
        was_training = self.training
        self.eval()
        try:
            with torch.inference_mode():
                out = [self._decode_fused(z[i : i + batch_size]) for i in range(0, z.shape[0], batch_size)]
        finally:
            self.train(was_training)
        s = self.input_size
        if not out:
            return np.zeros((0, s, s), dtype=np.float32)
        return torch.cat(out)[:, 0].contiguous().numpy().astype(np.float32, copy=False)

    def reconstruct(self, maps: Any, batch_size: int = 64) -> np.ndarray:
        """``decode(encode(maps))``: probabilities ``(n, S, S)``."""
        return self.decode(self.encode(maps, batch_size), batch_size)

    def encoder_flops(self) -> int:
        """Multiply-adds x 2 of one encoder pass on one map (convs only)."""
        flops, side, cin = 0, self.input_size, 1
        for cout in self.channels:
            side //= 2
            flops += 2 * cin * cout * 16 * side * side
            cin = cout
        return flops

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
