"""Primitives of the official heads, written with torch's own ops.

Module numbering follows the official modules (`models/blocks.py linear_relu_ln`,
`AsymmetricFFN`, `models/attention.py MultiheadFlashAttention`) so that state-dict names equal
the checkpoint's.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn


def lrl(c: int, in_loops: int, out_loops: int, in_dims: int | None = None) -> list[nn.Module]:
    """`linear_relu_ln`: out_loops x [(Linear, ReLU) x in_loops, LayerNorm(c)]."""
    d = c if in_dims is None else in_dims
    mods: list[nn.Module] = []
    for _ in range(out_loops):
        for _ in range(in_loops):
            mods += [nn.Linear(d, c), nn.ReLU()]
            d = c
        mods.append(nn.LayerNorm(c))
    return mods


class Scale(nn.Module):
    """mmcv `Scale([1.0]*n)`: an elementwise learnable gain `.scale[n]`."""

    def __init__(self, n: int):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(n))

    def forward(self, x):
        return x * self.scale


class AsymmetricFFN(nn.Module):
    """`x = LN(x); identity_fc(x) + L2(ReLU(L1 x))`.

    The official `AsymmetricFFN.__init__` tests `in_channels == embed_dims` after its loop set
    `in_channels` to the hidden width, so `identity_fc` is always a Linear (quirk kept)."""

    def __init__(self, in_ch: int, ff: int, out: int):
        super().__init__()
        self.pre_norm = nn.LayerNorm(in_ch)
        self.layers = nn.Sequential(nn.Sequential(nn.Linear(in_ch, ff), nn.ReLU()), nn.Linear(ff, out))
        self.identity_fc = nn.Linear(in_ch, out)

    def forward(self, x):
        x = self.pre_norm(x)
        return self.identity_fc(x) + self.layers(x)


class Mha(nn.Module):
    """`MultiheadFlashAttention` (FlashMHA core, fp32 here): `identity + out_proj(MHA(q+qpos, k+kpos, v))`.

    Defaults as in the official `forward`: key = query, value = key (both before any positional
    term is added), key_pos = query_pos when the shapes agree, identity = query. The official
    core runs in fp16 (flash-attn); this reference keeps fp32 (see docs/perception-graph.md).
    """

    def __init__(self, dims: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(dims, heads, batch_first=True)

    def forward(self, query, key=None, value=None, query_pos=None, key_pos=None):
        if key is None:
            key = query
        if value is None:
            value = key
        identity = query
        if key_pos is None and query_pos is not None and query_pos.shape == key.shape:
            key_pos = query_pos
        q = query if query_pos is None else query + query_pos
        k = key if key_pos is None else key + key_pos
        out, _ = self.attn(q[None], k[None], value[None], need_weights=False)
        return identity + out[0]


def topk_indices(conf: torch.Tensor, k: int) -> torch.Tensor:
    """The official `instance_bank.topk` indices for batch 1: the k largest, descending.

    `torch.topk` on CUDA leaves the order of equal values unspecified; here equal values keep
    the lower index first (stable sort), the rule the Rust side follows too.
    """
    return torch.sort(conf, descending=True, stable=True).indices[:k]


def gen_sineembed_for_position(pos: torch.Tensor, hidden: int) -> torch.Tensor:
    """DAB-DETR sine embedding of (x, y) in raw units; output cat(pos_y, pos_x), `hidden` dims."""
    half = hidden // 2
    dim_t = torch.arange(half, dtype=torch.float32)
    dim_t = 10000 ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / half)
    x = pos[..., 0] * (2 * math.pi)
    y = pos[..., 1] * (2 * math.pi)
    px = x[..., None] / dim_t
    py = y[..., None] / dim_t
    px = torch.stack((px[..., 0::2].sin(), px[..., 1::2].cos()), dim=-1).flatten(-2)
    py = torch.stack((py[..., 0::2].sin(), py[..., 1::2].cos()), dim=-1).flatten(-2)
    return torch.cat((py, px), dim=-1)
