"""Torch reference of the official longitudinal head (`head.longitudinal_head`).

Our own code following the official semantics (class `DrivePathPredictor`,
`DrivePathBank.get`, `obtain_traj_given_speed`, `project_distance_to_drivepath`,
`SpeedAwarePlanQueryDecoder`, `BlockAR`, `compute_corners_torch`; see `docs/longitudinal.md`),
with the same state-dict names under `head.longitudinal_head.` as the Rust loader
(`common/model/src/longitudinal/`). Single frame, batch 1, fp32.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import load_file

from .layers import AsymmetricFFN, Scale, gen_sineembed_for_position, lrl

PREFIX = "head.longitudinal_head."
BOX_DIM = 11
OPS = ("reference", "agents", "map", "temporal", "ffn", "refine")
"""The op groups of one layer whose wall time `LongitudinalHead.times` sums over the layers
(`bench_planning.py`; the Rust spans `longitudinal_{op}`)."""


def sincos_table(dim: int, n: int) -> torch.Tensor:
    """`get_1d_sincos_pos_embed_from_grid(dim, arange(n))` in f64, returned as f32."""
    omega = 1.0 / 10000 ** (np.arange(dim // 2, dtype=np.float64) / (dim / 2.0))
    ang = np.arange(n, dtype=np.float64)[:, None] * omega[None]
    return torch.from_numpy(np.concatenate([np.sin(ang), np.cos(ang)], axis=1)).float()


class DistanceAttention(nn.Module):
    """q/k/v projections without bias, `proj`, `dist_mlp`; logits + tau(key)·distance."""

    def __init__(self, e: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q_attn = nn.Linear(e, e, bias=False)
        self.k_attn = nn.Linear(e, e, bias=False)
        self.v_attn = nn.Linear(e, e, bias=False)
        self.proj = nn.Linear(e, e)
        self.dist_mlp = nn.Sequential(nn.Linear(e, e), nn.ReLU(), nn.Linear(e, heads))

    def forward(self, q, k, v, dist):
        # q [B, N, E], k/v [B, S, E], dist [B, S]
        b, n, e = q.shape
        s, h = k.shape[1], self.heads
        tau = self.dist_mlp(k)  # [B, S, H]
        qh = self.q_attn(q).reshape(b, n, h, e // h).transpose(1, 2)
        kh = self.k_attn(k).reshape(b, s, h, e // h).transpose(1, 2)
        vh = self.v_attn(v).reshape(b, s, h, e // h).transpose(1, 2)
        logits = qh @ kh.transpose(-1, -2) / math.sqrt(e // h)
        # official: distances negated, then `attn - tau * distances`
        logits = logits - tau.permute(0, 2, 1)[:, :, None, :] * (-dist)[:, None, None, :]
        out = (logits.softmax(-1) @ vh).transpose(1, 2).reshape(b, n, e)
        return self.proj(out)


class DistMha(nn.Module):
    """MultiheadFlashAttention(distance_attention=True): identity + attn."""

    def __init__(self, e: int, heads: int):
        super().__init__()
        self.attn = DistanceAttention(e, heads)

    def forward(self, query, key, value, dist, query_pos=None, key_pos=None):
        q = query if query_pos is None else query + query_pos
        k = key if key_pos is None else key + key_pos
        return query + self.attn(q, k, value, dist)


class PlainMha(nn.Module):
    """MultiheadFlashAttention without distance: identity + torch MHA (batched sequences)."""

    def __init__(self, e: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(e, heads, batch_first=True)

    def forward(self, query, key, value):
        out, _ = self.attn(query, key, value, need_weights=False)
        return query + out


class CausalAttention(nn.Module):
    """CausalFlashAttention: packed c_attn and c_proj without bias, loaded `scale`."""

    def __init__(self, e: int, heads: int):
        super().__init__()
        self.heads = heads
        self.c_attn = nn.Linear(e, 3 * e, bias=False)
        self.c_proj = nn.Linear(e, e, bias=False)
        self.register_buffer("scale", torch.tensor(1.0 / math.sqrt(e / heads)))

    def forward(self, x):
        b, t, e = x.shape
        h = self.heads
        q, k, v = self.c_attn(x).split(e, dim=2)
        q, k, v = (y.reshape(b, t, h, e // h).transpose(1, 2) for y in (q, k, v))
        logits = (q @ k.transpose(-1, -2)) * self.scale
        blocked = torch.ones(t, t, dtype=torch.bool).triu(1)
        logits = logits.masked_fill(blocked, float("-inf"))
        y = (logits.softmax(-1) @ v).transpose(1, 2).reshape(b, t, e)
        return self.c_proj(y)


class Mlp(nn.Module):
    def __init__(self, e: int):
        super().__init__()
        self.c_fc = nn.Linear(e, 4 * e)
        self.c_proj = nn.Linear(4 * e, e)

    def forward(self, x):
        return self.c_proj(F.gelu(self.c_fc(x)))


class BlockAR(nn.Module):
    def __init__(self, e: int, heads: int):
        super().__init__()
        self.ln_temporal = nn.LayerNorm(e)
        self.ln_mlp_1 = nn.LayerNorm(e)
        self.temporal_attn = CausalAttention(e, heads)
        self.mlp_1 = Mlp(e)

    def forward(self, x):
        x = x + self.temporal_attn(self.ln_temporal(x))
        return x + self.mlp_1(self.ln_mlp_1(x))


class Refine(nn.Module):
    def __init__(self, e: int):
        super().__init__()
        self.regress_layers = nn.Sequential(*lrl(e, 2, 2), nn.Linear(e, 1), Scale(1))
        self.score_layer = nn.Sequential(*lrl(e, 1, 2), nn.Linear(e, 1))


class Encoder(nn.Module):
    def __init__(self, e: int, n_in: int):
        super().__init__()
        self.pos_fc = nn.Sequential(*lrl(e, 1, 2, n_in))

    def forward(self, x):
        return self.pos_fc(x)


class Bank(nn.Module):
    def __init__(self, q: int, u: int, e: int):
        super().__init__()
        self.instance_feature = nn.Parameter(torch.zeros(q, u, e))


class HistoryBank(nn.Module):
    def __init__(self, n: int, e: int):
        super().__init__()
        self.temporal_posi_embedding = nn.Parameter(torch.zeros(n, e))


# ---------------------------------------------------------------------------------------------
# geometry (official datasets/utils.py obtain_traj_given_speed, models/utils.py
# project_distance_to_drivepath)


def speed_anchors(path: torch.Tensor, step: torch.Tensor, fixed: bool) -> torch.Tensor:
    """path [N, T, 2] per-step, step [N] (m per step) -> per-step anchors [N, T, 2]."""
    n, t, _ = path.shape
    vertices = torch.cat([torch.zeros(n, 1, 2), path.cumsum(1)], 1)
    seg = vertices[:, 1:] - vertices[:, :-1]
    seg_len = seg.norm(dim=2)
    cum = torch.cat([torch.zeros(n, 1), seg_len.cumsum(1)], 1)
    target = step[:, None].repeat(1, t).cumsum(1)
    idx = torch.searchsorted(cum.contiguous(), target.contiguous(), right=False)
    hi = t if fixed else min(6, t)
    c = idx.clamp(1, hi)
    g0 = (c - 1)[..., None].expand(-1, -1, 2)
    g1 = c[..., None].expand(-1, -1, 2)
    p0, p1 = vertices.gather(1, g0), vertices.gather(1, g1)
    d0, d1 = cum.gather(1, c - 1), cum.gather(1, c)
    ratio = (target - d0) / (d1 - d0).clamp(min=1e-6)
    pos = p0 + ratio[..., None] * (p1 - p0)
    first = (target / seg_len[:, :1].clamp(min=1e-6))[..., None] * seg[:, :1]
    pos = torch.where((idx == 0)[..., None], first, pos)
    out_from = t + 1 if fixed else t
    end = vertices[:, -1:].expand(-1, t, -1)
    pos = torch.where((idx >= out_from)[..., None], end, pos)
    return torch.diff(pos, dim=1, prepend=torch.zeros(n, 1, 2))


def project_distances(path: torch.Tensor, dist: torch.Tensor, fixed: bool) -> torch.Tensor:
    """path [N, T, 2] per-step, dist [N, T] per-step -> per-step positions [N, T, 2]."""
    seg_len = path.norm(dim=2)
    cum = torch.cat([torch.zeros_like(seg_len[:, :1]), seg_len.cumsum(1)], 1)
    vertices = torch.cat([torch.zeros_like(path[:, :1]), path.cumsum(1)], 1)
    d = dist.cumsum(1)
    total = cum[:, -1:]
    d = torch.where(d > total, total, d)
    ratio = ((d[:, :, None] - cum[:, None, :-1]) / (seg_len[:, None, :] + 1e-6)).clamp(0, 1)
    pts = vertices[:, None, :-1] + ratio[..., None] * (vertices[:, None, 1:] - vertices[:, None, :-1])
    inside = (d[:, :, None] >= cum[:, None, :-1]) & (d[:, :, None] <= cum[:, None, 1:])
    if fixed:  # only the first counted segment
        first = inside & (inside.cumsum(2) == 1)
        inside = first
    res = (pts * inside[..., None]).sum(2)
    return torch.diff(res, dim=1, prepend=torch.zeros_like(res[:, :1]))


# ---------------------------------------------------------------------------------------------
# agents (official DrivePathPredictor.obtain_perception_object_features, interpolate_traj,
# find_traffic_lights, compute_corners_torch)


def interpolate_2hz_to_5hz(abs_pos: torch.Tensor, n_out: int) -> torch.Tensor:
    """abs_pos [N, n_in, 2] at i/2 s -> per-step [N, n_out, 2] at k/5 s (first step zero)."""
    n_in = abs_pos.shape[1]
    t_in = torch.arange(n_in) / 2
    t_out = torch.arange(n_out) / 5
    idx = torch.searchsorted(t_in, t_out, right=True)
    lo = (idx - 1).clamp(0, n_in - 1)
    hi = idx.clamp(0, n_in - 1)
    t0, t1 = t_in[lo], t_in[hi]
    alpha = torch.where(idx < n_in, (t_out - t0) / torch.where(t1 > t0, t1 - t0, torch.ones(())), 0.0)
    p = abs_pos[:, lo] * (1 - alpha)[None, :, None] + abs_pos[:, hi] * alpha[None, :, None]
    p = torch.where((idx >= n_in)[None, :, None], abs_pos[:, -1:], p)
    return torch.diff(p, dim=1, prepend=p[:, :1])


def box_corners(steps, hl, hw, init):
    """steps [N, S, 2] per-step, hl/hw [N], init [N, 3] -> corners [N, S, 4, 2], centres [N, S, 2]."""
    dx, dy = steps[..., 0], steps[..., 1]
    nonzero = (dx.abs() > 1e-6) | (dy.abs() > 1e-6)
    xs = torch.where(nonzero, dx, torch.full_like(dx, 1e-6)).clamp(-1e6, 1e6)
    ys = torch.where(nonzero, dy, torch.full_like(dy, 1e-6)).clamp(-1e6, 1e6)
    raw = torch.atan2(ys, xs)
    short = torch.sqrt(dx**2 + dy**2) < 1e-1
    cols = [torch.where(short[:, 0], init[:, 2], raw[:, 0])]
    for t in range(1, steps.shape[1]):
        cols.append(torch.where(short[:, t], cols[-1], raw[:, t]))
    ang = torch.stack(cols, 1)
    dyaw = torch.remainder(torch.diff(ang, dim=1) + np.pi, 2 * np.pi) - np.pi
    yaw = torch.cat([ang[:, :1], ang[:, :1] + dyaw.cumsum(1)], 1)
    pos = steps.cumsum(1) + init[:, None, :2]
    lx = torch.stack([hl, hl, -hl, -hl], -1)[:, None]
    ly = torch.stack([hw, -hw, -hw, hw], -1)[:, None]
    c, s = yaw.cos()[..., None], yaw.sin()[..., None]
    gx = c * lx - s * ly + pos[..., 0:1]
    gy = s * lx + c * ly + pos[..., 1:2]
    return torch.stack([gx, gy], -1), pos


class LongitudinalHead(nn.Module):
    def __init__(self, cfg: dict, e: int):
        super().__init__()
        self.cfg = cfg
        m, t = cfg["modes"], cfg["path_points"]
        s, u, k = len(cfg["speed_range"]), t + 1, cfg["agents_top_k"]
        h, L = cfg["num_heads"], cfg["layers"]
        self.e, self.m, self.s, self.t, self.u, self.k = e, m, s, t, u, k
        self.agents_class_embedding = nn.Parameter(torch.zeros(cfg["agent_classes"], e))
        self.instance_bank = Bank(m * s, u, e)
        self.anchor_encoder = Encoder(e, 2 * t)
        self.traj_encoder = nn.Sequential(nn.Linear(64, e), nn.ReLU())
        self.HistoryPlanBank = HistoryBank(cfg["history_slots"], e)
        ops = []
        for _ in range(L):
            ops += [PlainMha(e, h), nn.LayerNorm(e), DistMha(e, h), nn.LayerNorm(e),
                    DistMha(e, h), nn.LayerNorm(e), BlockAR(e, h), nn.LayerNorm(e),
                    AsymmetricFFN(e, cfg["ffn_dims"], e), Refine(e)]
        self.layers = nn.ModuleList(ops)
        self.register_buffer("agent_position_embedding", sincos_table(e, k), persistent=False)
        self.register_buffer("temporal_position_embed", sincos_table(e, u), persistent=False)
        # wall time (s) of the last forward: `layer{i}` per layer, `op.{name}` per op group
        # summed over the layers (OPS), for bench_planning.py
        self.times: dict[str, float] = {}
        means = [np.array(r).mean() for r in cfg["speed_range"]]
        # official: f64 means x f64 speed_scale, cast to f32
        self.steps = [float(np.float32(v * cfg["step_dt"])) for v in means]

    def load(self, path: str) -> int:
        sd = {k[len(PREFIX):]: v for k, v in load_file(path).items() if k.startswith(PREFIX)}
        self.load_state_dict(sd, strict=True)
        return len(sd)

    # -----------------------------------------------------------------------------------------
    def agents(self, det_anchor, det_cls, det_traj):
        cfg, k, u = self.cfg, self.k, self.u
        sig = det_cls.sigmoid()
        conf_all = sig.max(-1).values
        conf, idx = conf_all.topk(k)
        cls = sig[idx].argmax(-1)
        a = det_anchor[idx]
        box = torch.cat([a[:, :3], a[:, 3:6].exp(), torch.atan2(a[:, 6], a[:, 7])[:, None]], -1)
        traj = det_traj[idx].clone()
        low = conf < cfg["agent_confidence"]
        box[low] = 0.0
        traj[low] = 0.0
        steps2 = torch.cat([torch.zeros(k, 1, 2), traj], 1)
        steps5 = interpolate_2hz_to_5hz(steps2.cumsum(1), steps2.shape[1] * 5 // 2)[:, :u]
        corners, centers = box_corners(steps5, box[:, 3] / 2, box[:, 4] / 2, box[:, [0, 1, 6]])
        emb = gen_sineembed_for_position(corners, 16).reshape(k, u, 64)
        emb = self.traj_encoder(emb) + self.agents_class_embedding[cls][:, None]
        dist = box[:, :2].norm(dim=-1)
        light = 0
        lc = cfg["light_classes"]
        cand = [j for j in range(k) if int(cls[j]) in lc and float(box[j, 1]) > 0]
        if cand:
            ang = torch.rad2deg(torch.atan2(box[cand, 0], box[cand, 1] + 0.0001))
            j = cand[int(ang.abs().argmin())]
            a_j = float(ang.abs().min())
            d_j = float(torch.sqrt(box[j, 0] ** 2 + box[j, 1] ** 2))
            if a_j <= cfg["light_max_angle_deg"] and cfg["light_min_dist"] <= d_j <= cfg["light_max_dist"]:
                light = int(cls[j]) - lc[0] + 1
        return dict(index=idx, confidence=conf, cls=cls, corners=corners, centers=centers,
                    embed=emb, dist=dist, light=light)

    def forward(self, x: dict) -> dict:
        cfg = self.cfg
        e, m, s, t, u, k = self.e, self.m, self.s, self.t, self.u, self.k
        q = m * s
        fixed_anchor = cfg["anchor_segments"] == "fixed"
        fixed_proj = cfg["path_projection"] == "fixed"
        out, dbg = {}, {}
        paths = x["drive_paths"].reshape(m, t, 2)
        qpath = paths.repeat_interleave(s, 0)  # [Q, T, 2], index s*mode + speed
        steps = torch.tensor(self.steps, dtype=torch.float32).repeat(m)
        anchor = speed_anchors(qpath, steps, fixed_anchor).reshape(q, 2 * t)
        out["anchors"] = anchor.reshape(m, s, t, 2)
        embed = self.anchor_encoder(anchor)
        path_kv = (self.anchor_encoder(paths.reshape(m, 2 * t)) + x["mode_feature"]).repeat_interleave(s, 0)
        dbg["path_embed"] = path_kv
        f = self.instance_bank.instance_feature.clone()

        ag = self.agents(x["det_anchor"], x["det_cls"], x["det_traj"])
        dbg["agent_embed"] = ag["embed"]
        dbg["agent_dist"] = ag["dist"]
        agent_kv = (ag["embed"] + self.agent_position_embedding[:, None]).transpose(0, 1)  # [U, K, E]

        fm = cfg["map_top_k"]
        _, midx = x["map_cls"].sigmoid().max(-1).values.topk(fm)
        mfeat, membed = x["map_feat"][midx], x["map_embed"][midx]
        mdist = x["map_anchor"][midx].reshape(fm, -1, 2).mean(-2).norm(dim=-1)
        dbg["map_index"], dbg["map_dist"] = midx, mdist

        self.times = {}

        def lap(key: str, since: float) -> float:
            now = time.perf_counter()
            self.times[key] = self.times.get(key, 0.0) + now - since
            return now

        for li in range(cfg["layers"]):
            t_layer = tick = time.perf_counter()
            ops = self.layers[10 * li: 10 * li + 10]
            kv = path_kv[:, None]
            f = ops[1](ops[0](f, kv, kv))
            dbg[f"layer{li}.feat_ref"] = f
            tick = lap("op.reference", tick)
            qry = (f + embed[:, None]).transpose(0, 1)  # [U, Q, E]
            dist = ag["dist"][None].expand(u, k)
            f = ops[3](ops[2](qry, agent_kv, agent_kv, dist).transpose(0, 1))
            dbg[f"layer{li}.feat_cross"] = f
            tick = lap("op.agents", tick)
            flat = f.reshape(1, q * u, e)
            pos = embed[:, None].expand(q, u, e).reshape(1, q * u, e)
            f = ops[4](flat, mfeat[None], mfeat[None], mdist[None], query_pos=pos, key_pos=membed[None])
            f = ops[5](f.reshape(q, u, e))
            dbg[f"layer{li}.feat_map"] = f
            tick = lap("op.map", tick)
            f = ops[7](ops[6](f + self.temporal_position_embed[None] + embed[:, None]))
            dbg[f"layer{li}.feat_temporal"] = f
            tick = lap("op.temporal", tick)
            f = ops[8](f)
            dbg[f"layer{li}.feat_ffn"] = f
            tick = lap("op.ffn", tick)
            ref = ops[9]
            r = ref.regress_layers(f + embed[:, None])[..., 0]  # [Q, U]
            score = ref.score_layer(f)[..., 0].mean(-1)  # [Q]
            pd = r[:, 1:] + anchor.reshape(q, t, 2).norm(dim=-1)
            anchor = project_distances(qpath, pd, fixed_proj).reshape(q, 2 * t)
            embed = self.anchor_encoder(anchor)
            dbg[f"layer{li}.prediction"] = anchor
            dbg[f"layer{li}.scores"] = score.reshape(m, s)
            dbg[f"layer{li}.distance"] = pd
            lap("op.refine", tick)
            lap(f"layer{li}", t_layer)

        cand = anchor.reshape(m, s, t, 2)
        out["candidates"] = cand
        out["candidates_abs"] = cand.cumsum(2)
        out["scores"] = score.reshape(m, s)
        out["distances"] = pd.reshape(m, s, t)
        out["agent_index"] = ag["index"]
        out["agent_confidence"] = ag["confidence"]
        out["agent_class"] = ag["cls"]
        out["agent_corners"] = ag["corners"]
        out["agent_centers"] = ag["centers"]
        out["light_state"] = torch.tensor([ag["light"]], dtype=torch.int64)
        return out, dbg
