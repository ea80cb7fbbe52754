"""Torch reference of the drive-path predictor (`head.motion_plan_head`) and the plan side of the
query fusion (`head.fusion_model` temp_cross_gnn / cross_gnn), written from our reading of the
official code (see docs/drive-path.md for every source). Same state-dict names as the checkpoint.

One `DrivePathRef` holds both prefixes; `forward_frame(...)` runs one frame (its 6 layers, the
fusion between stage 0 and stage 1 of layers 1..L-1) and caches the final queries in the history.
"""

from __future__ import annotations

import math
import time
import tomllib
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn

from .deformable import Dfa, PolylineKeyPoints
from .layers import AsymmetricFFN, Mha, lrl

GRANULARITIES = 4
LOW_FREQUENCY = (1, 3)  # 5 m path, 2 Hz
EGO_STATUS_DIM = 10
FPN_LEVELS = 4


@dataclass
class DrivePathCfg:
    embed_dims: int
    num_heads: int
    num_groups: int
    cameras: int
    layers: int
    image_width: int
    image_height: int
    modes: int = 6
    path_points: int = 15
    low_frequency_points: int = 6
    history_frames: int = 50
    max_time_interval: float = 2.0
    force_check_timeinterval: bool = True
    commands: int = 7
    target_line_points: int = 6
    fusion_agents: int = 50
    fusion_map: int = 25
    fusion_position_rows: int = 1024
    seed: int = 0

    @property
    def queries(self) -> int:
        return self.modes * GRANULARITIES

    @property
    def anchor_dim(self) -> int:
        return 2 * self.path_points

    def level_hw(self, level: int) -> tuple[int, int]:
        s = 4 << level
        return self.image_height // s, self.image_width // s


def load_drive_path_config(path: str) -> DrivePathCfg:
    with open(path, "rb") as f:
        raw = tomllib.load(f)
    m = raw["model"]
    return DrivePathCfg(embed_dims=m["embed_dims"], num_heads=m["num_heads"], num_groups=m["num_groups"],
                        cameras=m["cameras"], layers=m["decoder_layers"], image_width=m["image_width"],
                        image_height=m["image_height"], fusion_agents=m["plan_num_det"],
                        fusion_map=m["plan_num_map"], seed=int(raw.get("weights", {}).get("seed", 0)),
                        **raw.get("drive_path", {}))


def sincos_table(rows: int, c: int) -> torch.Tensor:
    """1-D sin-cos table: row p = [sin(p w_i) ..., cos(p w_i) ...], w_i = 1/10000^(i/(c/2)), float64."""
    half = c // 2
    omega = 1.0 / 10000 ** (np.arange(half, dtype=np.float64) / half)
    ang = np.arange(rows, dtype=np.float64)[:, None] * omega[None, :]
    return torch.from_numpy(np.concatenate([np.sin(ang), np.cos(ang)], axis=1)).float()


def target_line(near, far, points: int) -> torch.Tensor:
    """The near->far target line as the dataset pipeline builds it (numpy float64, then f32), flat [2P]."""
    p0 = np.asarray(near, dtype=np.float64)
    p1 = np.asarray(far, dtype=np.float64)
    t = np.linspace(0.0, 1.0, points)
    line = p0[None, :] + t[:, None] * (p1 - p0)[None, :]
    return torch.from_numpy(line.reshape(-1)).float()


class DistanceAttentionRef(nn.Module):
    """Scaled dot-product attention with a learned per-key distance bias (no q/k/v bias)."""

    def __init__(self, c: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q_attn = nn.Linear(c, c, bias=False)
        self.k_attn = nn.Linear(c, c, bias=False)
        self.v_attn = nn.Linear(c, c, bias=False)
        self.proj = nn.Linear(c, c)
        self.dist_mlp = nn.Sequential(nn.Linear(c, c), nn.ReLU(), nn.Linear(c, heads))

    def forward(self, q, k, v, distances=None):
        t, s, c = q.shape[0], k.shape[0], q.shape[1]
        d = c // self.heads
        qh = self.q_attn(q).reshape(t, self.heads, d).transpose(0, 1)
        kh = self.k_attn(k).reshape(s, self.heads, d).transpose(0, 1)
        vh = self.v_attn(v).reshape(s, self.heads, d).transpose(0, 1)
        logits = qh @ kh.transpose(1, 2) / math.sqrt(d)  # [H, T, S]
        if distances is not None:
            tau = self.dist_mlp(k)  # from the (position-added) key rows, [S, H]
            # the official negates the distances and subtracts tau * (-d): a bias of +tau * d
            neg = -distances
            logits = logits - tau.transpose(0, 1)[:, None, :] * neg[None, None, :]
        w = logits.softmax(dim=-1)
        return self.proj((w @ vh).transpose(0, 1).reshape(t, c))


class DistanceMha(nn.Module):
    """The wrapper: identity + attn(query + query_pos, key + key_pos, value, distances)."""

    def __init__(self, c: int, heads: int):
        super().__init__()
        self.attn = DistanceAttentionRef(c, heads)

    def forward(self, query, key, value, query_pos, key_pos, distances=None):
        return query + self.attn(query + query_pos, key + key_pos, value, distances)


class PointEncoder(nn.Module):
    """SparsePoint3DEncoder: pos_fc = lrl(C, 1, 2) on the flat points."""

    def __init__(self, c: int, inputs: int):
        super().__init__()
        self.pos_fc = nn.Sequential(*lrl(c, 1, 2, inputs))

    def forward(self, x):
        return self.pos_fc(x)


class PlanBank(nn.Module):
    """instance_bank: learned queries, per-step anchors, frozen slot embedding; FIFO history."""

    def __init__(self, cfg: DrivePathCfg):
        super().__init__()
        q, c = cfg.queries, cfg.embed_dims
        self.anchor = nn.Parameter(torch.zeros(q, cfg.anchor_dim))
        self.instance_feature = nn.Parameter(torch.zeros(q, c))
        self.temporal_posi_embedding = nn.Parameter(sincos_table(cfg.history_frames, c), requires_grad=False)
        self.h = cfg.history_frames
        self.feats: list[torch.Tensor] = []
        self.anchors: list[torch.Tensor] = []
        self.last_t = None


class MultiHeadRefine(nn.Module):
    """MaplikePlanQueryDecoder (mutil_head=True): granularity-averaged offsets, logits, ego status."""

    def __init__(self, c: int, modes: int, anchor_dim: int):
        super().__init__()
        self.modes, self.anchor_dim = modes, anchor_dim
        self.layers = nn.Module()
        self.layers.conv1 = nn.Conv1d(c, c, kernel_size=1)
        self.layers.conv2 = nn.Conv1d(c, GRANULARITIES * anchor_dim, kernel_size=1)
        self.cls_layers = nn.Sequential(*lrl(c, 1, 2), nn.Linear(c, 1))
        self.plan_status_branch = nn.Sequential(nn.Linear(c, c), nn.ReLU(), nn.Linear(c, c), nn.ReLU(),
                                                nn.Linear(c, EGO_STATUS_DIM))

    def forward(self, f, e, anchor):
        m, c = self.modes, f.shape[1]
        fbar = f.reshape(m, GRANULARITIES, c).mean(dim=1)
        ebar = e.reshape(m, GRANULARITIES, c).mean(dim=1)
        x = (fbar + ebar)[:, :, None]  # [M, C, 1]: Conv1d over a length-1 sequence
        delta = self.layers.conv2(torch.relu(self.layers.conv1(x)))[:, :, 0]  # [M, 4*2S]
        pred = delta.reshape(m * GRANULARITIES, self.anchor_dim) + anchor
        cls = self.cls_layers(fbar)[:, 0]
        status = self.plan_status_branch(fbar)
        return pred, cls, status, fbar


class PlanLayerIdx:
    """Index arithmetic of the official op lists: layer 0 = [add_navigation, norm, deformable,
    ffn, norm, refine], layers >= 1 prepend temp_gnn."""

    @staticmethod
    def base(i: int) -> int:
        return 0 if i == 0 else 6 + 7 * (i - 1)

    @staticmethod
    def count(layers: int) -> int:
        return 6 + 7 * (layers - 1)


class MotionPlanHead(nn.Module):
    """`head.motion_plan_head`."""

    def __init__(self, cfg: DrivePathCfg):
        super().__init__()
        c, s = cfg.embed_dims, cfg.path_points
        self.cfg = cfg
        self.instance_bank = PlanBank(cfg)
        self.anchor_encoder = PointEncoder(c, cfg.anchor_dim)
        self.anchor_encoder_low_frency = PointEncoder(c, 2 * cfg.low_frequency_points)
        self.tp_encoder = nn.Sequential(*lrl(c, 1, 2, 2 * cfg.target_line_points))
        self.cmd_codebook = nn.Embedding(cfg.commands, c)
        mods: list[nn.Module | None] = [None] * PlanLayerIdx.count(cfg.layers)
        for i in range(cfg.layers):
            b, off = PlanLayerIdx.base(i), (0 if i == 0 else 1)
            if i > 0:
                mods[b] = Mha(c, cfg.num_heads)
            mods[b + 1 + off] = nn.LayerNorm(c)
            mods[b + 2 + off] = Dfa(c, cfg.num_groups, FPN_LEVELS, PolylineKeyPoints(c, s), s * 15)
            mods[b + 3 + off] = AsymmetricFFN(c, 4 * c, c)
            mods[b + 4 + off] = nn.LayerNorm(c)
            mods[b + 5 + off] = MultiHeadRefine(c, cfg.modes, cfg.anchor_dim)
        self.layers = nn.ModuleList(mods)

    def encode_anchor(self, anchor):
        """anchor [..., Q, 2S] -> [..., Q, C]: 5 m / 2 Hz rows through the low-frequency encoder on
        their first 2L values, the others through anchor_encoder."""
        q = anchor.shape[-2]
        out = []
        for r in range(q):
            g = r % GRANULARITIES
            row = anchor[..., r, :]
            if g in LOW_FREQUENCY:
                out.append(self.anchor_encoder_low_frency(row[..., : 2 * self.cfg.low_frequency_points]))
            else:
                out.append(self.anchor_encoder(row))
        return torch.stack(out, dim=-2)


class FusionPlanOps(nn.Module):
    """`head.fusion_model` minus perception's agent_cross_map (indices 6(b-1)+4, +5)."""

    def __init__(self, cfg: DrivePathCfg):
        super().__init__()
        c = cfg.embed_dims
        self.position_embd = nn.Embedding(cfg.fusion_position_rows, c)
        self.class_embed = nn.Embedding(2, c)
        mods: list[nn.Module | None] = []
        for _ in range(1, cfg.layers):
            mods += [DistanceMha(c, cfg.num_heads), nn.LayerNorm(c), DistanceMha(c, cfg.num_heads),
                     nn.LayerNorm(c), None, None]
        self.layers = nn.ModuleList(mods)


class DrivePathRef(nn.Module):
    def __init__(self, cfg: DrivePathCfg):
        super().__init__()
        self.cfg = cfg
        self.head = nn.Module()
        self.head.motion_plan_head = MotionPlanHead(cfg)
        self.head.fusion_model = FusionPlanOps(cfg)
        # wall time (s) of each decoder layer of the last frame, for bench_planning.py
        self.layer_times: list[float] = []

    # --- the history (InstanceBankPlan.get / cache) ---------------------------------------
    def _history(self, t: float):
        bank = self.head.motion_plan_head.instance_bank
        cfg = self.cfg
        q, c, a = cfg.queries, cfg.embed_dims, cfg.anchor_dim
        cleared = False
        if bank.last_t is None:
            bank.feats, bank.anchors = [], []
            cleared = True
        else:
            dt = torch.tensor(t - bank.last_t, dtype=torch.float64).float()
            if not (dt.abs() <= cfg.max_time_interval) and cfg.force_check_timeinterval:
                bank.feats = [torch.zeros(q, c) for _ in bank.feats]
                bank.anchors = [torch.zeros(q, a) for _ in bank.anchors]
                cleared = True
        while len(bank.feats) < bank.h:  # zero entries in front (oldest first)
            bank.feats.insert(0, torch.zeros(q, c))
            bank.anchors.insert(0, torch.zeros(q, a))
        feats = torch.stack(bank.feats, dim=1)  # [Q, H, C]
        value = feats + bank.temporal_posi_embedding[None]
        embed = self.head.motion_plan_head.encode_anchor(torch.stack(bank.anchors, dim=0)).transpose(0, 1)
        return value, embed, cleared

    def _cache(self, t: float, f, anchor):
        bank = self.head.motion_plan_head.instance_bank
        bank.feats.append(f.detach().clone())
        bank.anchors.append(anchor.detach().clone())
        while len(bank.feats) > bank.h:
            bank.feats.pop(0)
            bank.anchors.pop(0)
        bank.last_t = t

    # --- one frame -------------------------------------------------------------------------
    @torch.no_grad()
    def forward_frame(self, feats, projection, image_wh, fusion, command: int, tp_near, tp_far, t: float):
        """feats: list of [Ncam, C, H, W]; fusion: dict of the `fusion.*` tensors (temp_valid a bool)."""
        cfg, head, fus = self.cfg, self.head.motion_plan_head, self.head.fusion_model
        dbg = {}
        value, hist_embed, cleared = self._history(t)
        key = value + hist_embed
        f = head.instance_bank.instance_feature.clone()
        anchor = head.instance_bank.anchor.clone()
        e = head.encode_anchor(anchor)
        line = target_line(tp_near, tp_far, cfg.target_line_points)
        nav = head.cmd_codebook.weight[command] + head.tp_encoder(line[None])[0]
        dbg.update({"tp_line": line, "nav_embed": nav, "history_value": value, "history_embed": hist_embed})
        fa, fm = cfg.fusion_agents, cfg.fusion_map
        self.layer_times = []
        for i in range(cfg.layers):
            t_layer = time.perf_counter()
            b, off = PlanLayerIdx.base(i), (0 if i == 0 else 1)
            L = head.layers
            p = f"l{i}."
            if i > 0:  # temp_gnn: one query against its own history
                mha = L[b].attn
                out, _ = mha((f + e)[:, None, :], key, value, need_weights=False)
                f = f + out[:, 0]
            f = L[b + 1 + off](f + nav[None])
            dbg[p + "stage0"] = f
            if i > 0:
                base = 6 * (i - 1)
                if fusion["temp_valid"]:
                    tf, te, td = fusion["temp_feat"], fusion["temp_embed"], fusion["temp_dist"]
                    f = fus.layers[base](f, tf, te, e, te, td)
                else:
                    f = fus.layers[base](f, f, f, e, e, None)
                f = fus.layers[base + 1](f)
                dbg[p + "temp_cross"] = f
                ce = fus.class_embed.weight
                kf = torch.cat([fusion["agent_feat"][i - 1] + ce[0], fusion["map_feat"][i - 1] + ce[1]])
                ke = torch.cat([fusion["agent_embed"][i - 1], fusion["map_embed"][i - 1]])
                kd = torch.cat([fusion["agent_dist"][i - 1], fusion["map_dist"][i - 1]])
                assert kf.shape[0] == fa + fm
                f = fus.layers[base + 3](fus.layers[base + 2](f, kf, ke, e, ke, kd))
                dbg[p + "cross"] = f
            absolute = anchor.reshape(-1, cfg.path_points, 2).cumsum(dim=1).reshape(anchor.shape)
            cat = L[b + 2 + off](f, absolute, e, feats, projection, image_wh)
            f = cat[:, : cfg.embed_dims] + f  # residual_mode = 'add'
            dbg[p + "dfa"] = f
            f = L[b + 4 + off](L[b + 3 + off](f))
            dbg[p + "feature"] = f
            anchor, cls, status, fbar = L[b + 5 + off](f, e, anchor)
            e = head.encode_anchor(anchor)
            dbg.update({p + "prediction": anchor, p + "cls": cls, p + "status": status, p + "anchor_embed": e})
            self.layer_times.append(time.perf_counter() - t_layer)
        m, s = cfg.modes, cfg.path_points
        step = anchor.reshape(m, GRANULARITIES, s, 2)[:, 0]
        out = {
            "path.step": step,
            "path.abs": step.cumsum(dim=1),
            "path.logits": cls,
            "path.mode_feat": fbar,
            "path.prediction": anchor,
            "path.ego_status": status,
            "history_cleared": torch.tensor([1.0 if cleared else 0.0]),
        }
        self._cache(t, f, anchor)
        return out, dbg
