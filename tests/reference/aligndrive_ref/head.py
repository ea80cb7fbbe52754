"""The perception half of HiP-AD's unified decoder (`head.onedecoder_head.*`), batch size 1.

See docs/perception-graph.md for the op order and every [U] choice.
"""

from __future__ import annotations

import math
import time

import torch
import torch.nn as nn

from .config import FPN_LEVELS, ModelCfg
from .deformable import BoxKeyPoints, Dfa, PolylineKeyPoints
from .layers import AsymmetricFFN, Mha, Scale, gen_sineembed_for_position, lrl

BLOCK0 = ["concat", "gnn", "inter_gnn", "norm", "split", "deformable", "concat", "ffn", "norm", "split", "refine"]
BLOCKN = ["concat", "temp_gnn", "gnn", "inter_gnn", "norm", "split", "deformable", "concat", "ffn", "norm",
          "split", "refine"]


def operation_order(layers: int) -> list[str]:
    return BLOCK0 + BLOCKN * (layers - 1)


class SelfAttnOp(nn.Module):
    """gnn / temp_gnn: attns.0 det (decoupled, 2C), attns.1 map (C). temp_gnn's attns.2 is the plan's."""

    def __init__(self, c, heads):
        super().__init__()
        self.attns = nn.ModuleList([Mha(2 * c, heads), Mha(c, heads)])


class InterAttnOp(nn.Module):
    """inter_gnn: attns.1 det -> map (C). attns.0 ([plan] -> [det, map]) is the plan's."""

    def __init__(self, c, heads):
        super().__init__()
        self.attns = nn.ModuleDict({"1": Mha(c, heads)})


class Bank(nn.Module):
    """Instance-bank parameters (`anchor`, `instance_feature`) plus the temporal state (not params)."""

    def __init__(self, n, anchor_dim, c, n_temp, kind):
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(n, anchor_dim))
        self.instance_feature = nn.Parameter(torch.zeros(n, c))
        self.n, self.n_temp, self.kind = n, n_temp, kind
        self.reset()

    def reset(self):
        self.cached_feature = None
        self.cached_anchor = None
        self.confidence = None
        self.timestamp = None
        self.lidar2global = None
        self.mask = True


def project_boxes(anchor, t, dt):
    """`c' = R(c + v dt) + t`, yaw `R2 [cos, sin]` stored back as (sin', cos'), `v' = R v`."""
    r, tr = t[:3, :3], t[:3, 3]
    c = anchor[:, 0:3] + anchor[:, 8:11] * dt
    c = c @ r.T + tr
    cs = anchor[:, [7, 6]] @ t[:2, :2].T
    v = anchor[:, 8:11] @ r.T
    return torch.cat([c, anchor[:, 3:6], cs[:, 1:2], cs[:, 0:1], v], dim=-1)


def project_polylines(anchor, t):
    """`p' = R2 p + t2` for every point of each polyline."""
    n = anchor.shape[0]
    p = anchor.reshape(n, -1, 2) @ t[:2, :2].T + t[:2, 3]
    return p.reshape(n, -1)


class BoxEncoder(nn.Module):
    """SparseBox3DEncoder, decoupled cat form: pos(3) size(3) yaw(2) vel(3), lrl(d,1,4) each."""

    def __init__(self, c):
        super().__init__()
        dims = [c // 2, c // 8, c // 8, c // 4]
        self.pos_fc = nn.Sequential(*lrl(dims[0], 1, 4, 3))
        self.size_fc = nn.Sequential(*lrl(dims[1], 1, 4, 3))
        self.yaw_fc = nn.Sequential(*lrl(dims[2], 1, 4, 2))
        self.vel_fc = nn.Sequential(*lrl(dims[3], 1, 4, 3))

    def forward(self, a):
        return torch.cat([self.pos_fc(a[:, 0:3]), self.size_fc(a[:, 3:6]), self.yaw_fc(a[:, 6:8]),
                          self.vel_fc(a[:, 8:11])], dim=-1)


class PointEncoder(nn.Module):
    """SparsePoint3DEncoder: pos_fc = lrl(C,1,2) on the flat raw-metre polyline."""

    def __init__(self, c, n_in):
        super().__init__()
        self.pos_fc = nn.Sequential(*lrl(c, 1, 2, n_in))

    def forward(self, a):
        return self.pos_fc(a)


class BoxRefine(nn.Module):
    def __init__(self, c, ncls):
        super().__init__()
        self.layers = nn.Sequential(*lrl(c, 2, 2), nn.Linear(c, 11), Scale(11))
        self.cls_layers = nn.Sequential(*lrl(c, 1, 2), nn.Linear(c, ncls))
        self.quality_layers = nn.Sequential(*lrl(c, 1, 2), nn.Linear(c, 2))

    def forward(self, f, anchor, emb, dt):
        feat = f + emb
        out = self.layers(feat)
        pos = out[:, :8] + anchor[:, :8]
        vel = out[:, 8:] / dt + anchor[:, 8:]
        return torch.cat([pos, vel], dim=-1), self.cls_layers(f), self.quality_layers(feat)


class PolylineRefine(nn.Module):
    def __init__(self, c, n_out, ncls):
        super().__init__()
        self.layers = nn.Sequential(*lrl(c, 2, 2), nn.Linear(c, n_out), Scale(n_out))
        self.cls_layers = nn.Sequential(*lrl(c, 1, 2), nn.Linear(c, ncls))

    def forward(self, f, anchor, emb):
        return self.layers(f + emb) + anchor, self.cls_layers(f)


class MotionRefine(nn.Module):
    def __init__(self, c, steps):
        super().__init__()
        self.motion_cls_branch = nn.Sequential(*lrl(c, 1, 2), nn.Linear(c, 1))
        self.motion_reg_branch = nn.Sequential(nn.Linear(c, c), nn.ReLU(), nn.Linear(c, c), nn.ReLU(),
                                               nn.Linear(c, steps * 2))


def topk_rows(conf, k):
    """Indices of the k largest values (descending; ties by lower index, like a stable sort)."""
    order = sorted(range(conf.shape[0]), key=lambda i: (-float(conf[i]), i))
    return torch.tensor(order[:k], dtype=torch.long)


class OneDecoderPerception(nn.Module):
    """`head.onedecoder_head` restricted to det, map and motion."""

    def __init__(self, cfg: ModelCfg):
        super().__init__()
        self.cfg = cfg
        c, h, L = cfg.embed_dims, cfg.num_heads, cfg.decoder_layers
        self.ops = operation_order(L)
        layers = []
        for op in self.ops:
            if op in ("gnn", "temp_gnn"):
                layers.append(SelfAttnOp(c, h))
            elif op == "inter_gnn":
                layers.append(InterAttnOp(c, h))
            elif op == "norm":
                layers.append(nn.LayerNorm(c))
            elif op == "ffn":
                layers.append(AsymmetricFFN(2 * c, 4 * c, c))
            else:
                layers.append(nn.Identity())
        self.layers = nn.ModuleList(layers)
        self.fc_before = nn.Linear(c, 2 * c, bias=False)
        self.fc_after = nn.Linear(2 * c, c, bias=False)
        self.det_instance_bank = Bank(cfg.det_queries, 11, c, cfg.det_temporal, "det")
        self.map_instance_bank = Bank(cfg.map_queries, 2 * cfg.map_points, c, cfg.map_temporal, "map")
        self.det_anchor_encoder = BoxEncoder(c)
        self.map_anchor_encoder = PointEncoder(c, 2 * cfg.map_points)
        self.det_deformable = nn.ModuleList([
            Dfa(c, cfg.num_groups, FPN_LEVELS, BoxKeyPoints(c, cfg.det_learnable_points), cfg.det_points, True)
            for _ in range(L)])
        self.map_deformable = nn.ModuleList([
            Dfa(c, cfg.num_groups, FPN_LEVELS, PolylineKeyPoints(c, cfg.map_points), cfg.map_kps, False)
            for _ in range(L)])
        self.det_refine = nn.ModuleList([BoxRefine(c, cfg.det_classes) for _ in range(L)])
        self.map_refine = nn.ModuleList([PolylineRefine(c, 2 * cfg.map_points, cfg.map_classes) for _ in range(L)])
        self.motion_anchor = nn.Parameter(torch.zeros(cfg.det_classes, cfg.motion_modes, cfg.motion_steps, 2))
        self.motion_anchor_encoder = nn.Sequential(*lrl(c, 1, 1), nn.Linear(c, c))
        self.motion_refine = nn.ModuleDict({str(L - 1): MotionRefine(c, cfg.motion_steps)})

    # ----------------------------------------------------------------- banks
    def bank_get(self, bank: Bank, timestamp: float, l2g: torch.Tensor):
        """Returns (feature, anchor, temp_feature, temp_anchor, dt) per spec §5."""
        feat, anchor = bank.instance_feature.detach().clone(), bank.anchor.detach().clone()
        cfg = self.cfg
        if bank.cached_anchor is not None:
            dt = float(torch.tensor(timestamp - bank.timestamp, dtype=torch.float32))
            bank.mask = abs(dt) <= cfg.bank_max_time_interval
            t = (torch.linalg.inv(l2g.double()) @ bank.lidar2global.double()).float()
            if bank.kind == "det":
                bank.cached_anchor = project_boxes(bank.cached_anchor, t, dt)
            else:
                bank.cached_anchor = project_polylines(bank.cached_anchor, t)
            dt_out = dt if (dt != 0 and bank.mask) else cfg.bank_default_time_interval
            return feat, anchor, bank.cached_feature, bank.cached_anchor, dt_out
        bank.reset()
        return feat, anchor, None, None, cfg.bank_default_time_interval

    def bank_update(self, bank: Bank, feat, anchor, cls):
        if bank.cached_feature is None:
            return feat, anchor
        n_new = bank.n - bank.n_temp
        idx = topk_rows(cls.max(dim=-1).values, n_new)
        sel_f = torch.cat([bank.cached_feature, feat[idx]], dim=0)
        sel_a = torch.cat([bank.cached_anchor, anchor[idx]], dim=0)
        if not bank.mask:
            bank.confidence = torch.zeros_like(bank.confidence)
            return feat, anchor
        return sel_f, sel_a

    def bank_cache(self, bank: Bank, feat, anchor, cls, timestamp, l2g):
        if bank.n_temp <= 0:
            return
        cfg = self.cfg
        conf, cls_idx = cls.max(dim=-1)
        conf = conf.sigmoid()
        if bank.confidence is not None:
            conf = conf.clone()
            conf[: bank.n_temp] = torch.maximum(bank.confidence * cfg.bank_decay, conf[: bank.n_temp])
        idx = topk_rows(conf, bank.n_temp)
        bank.confidence = conf[idx]
        bank.cached_feature = feat[idx].clone()
        bank.cached_anchor = anchor[idx].clone()
        if bank.kind == "det" and cfg.det_static_classes:
            static = torch.zeros(cls.shape[0], dtype=torch.bool)
            for k in cfg.det_static_classes:
                static |= cls_idx == k
            bank.cached_anchor[static[idx], 8:] = 0.0
        bank.timestamp = timestamp
        bank.lidar2global = l2g.clone()

    # ------------------------------------------------------------ attention
    def decoupled(self, mha, f, emb, key_f=None, key_emb=None):
        """Decoupled attention: q=[f‖emb]; k=[kf‖kemb] (or q); v=fc_before(kf) (or the key itself)."""
        q = torch.cat([f, emb], dim=-1)
        if key_f is None:
            return self.fc_after(mha(q, None, self.fc_before(f)))
        k = torch.cat([key_f, key_emb], dim=-1)
        return self.fc_after(mha(q, k, self.fc_before(key_f)))

    def decoupled_temporal_self(self, mha, f, emb):
        """temp_gnn without memory: key = query, value = key (2C, no fc_before)."""
        q = torch.cat([f, emb], dim=-1)
        return self.fc_after(mha(q, None, None))

    # --------------------------------------------------------------- forward
    def forward(self, feats, proj, image_wh, timestamp, l2g):
        cfg = self.cfg
        L = cfg.decoder_layers
        det_f, det_a, tdet_f, tdet_a, _dt_det = self.bank_get(self.det_instance_bank, timestamp, l2g)
        map_f, map_a, tmap_f, tmap_a, dt_map = self.bank_get(self.map_instance_bank, timestamp, l2g)
        # HiP-AD quirk: the map bank's time interval overwrites the det bank's (same here unless
        # one bank has no memory).
        dt = dt_map
        det_e = self.det_anchor_encoder(det_a)
        map_e = self.map_anchor_encoder(map_a)
        tdet_e = self.det_anchor_encoder(tdet_a) if tdet_a is not None else None
        tmap_e = self.map_anchor_encoder(tmap_a) if tmap_a is not None else None
        out = {}
        snaps = {k: [] for k in ("det.layer_feat", "det.layer_embed", "map.layer_feat", "map.layer_embed")}
        dbg = {}
        block = -1
        det_cls = map_cls = det_q = None
        # wall time per decoder block (concat .. refine, motion excluded) and of the motion head,
        # for bench_perception.py (the Rust spans `decoder_layer{block}` and `motion`)
        self.block_times, self.motion_time = [], 0.0
        t_block = 0.0
        for i, op in enumerate(self.ops):
            m = self.layers[i]
            if op == "concat":
                if i == 0 or self.ops[i - 1] == "refine":
                    block += 1
                    t_block = time.perf_counter()
            elif op == "temp_gnn":
                if tdet_f is not None:
                    det_f = self.decoupled(m.attns[0], det_f, det_e, tdet_f, tdet_e)
                else:
                    det_f = self.decoupled_temporal_self(m.attns[0], det_f, det_e)
                if tmap_f is not None:
                    map_f = m.attns[1](map_f, tmap_f, tmap_f, query_pos=map_e, key_pos=tmap_e)
                else:
                    map_f = m.attns[1](map_f, None, None, query_pos=map_e)
            elif op == "gnn":
                det_f = self.decoupled(m.attns[0], det_f, det_e)
                map_f = m.attns[1](map_f, None, map_f, query_pos=map_e)
            elif op == "inter_gnn":
                snaps["det.layer_feat"].append(det_f)
                snaps["det.layer_embed"].append(det_e)
                snaps["map.layer_feat"].append(map_f)
                snaps["map.layer_embed"].append(map_e)
                det_f = m.attns["1"](det_f, map_f, map_f, query_pos=det_e, key_pos=map_e)
            elif op in ("norm", "ffn"):
                det_f, map_f = m(det_f), m(map_f)
            elif op == "deformable":
                d = {}
                det_f = self.det_deformable[block](det_f, det_a, det_e, feats, proj, image_wh, debug=d)
                map_f = self.map_deformable[block](map_f, map_a, map_e, feats, proj, image_wh)
                dbg[f"b{block}.det.kp"] = d["kp"]
                dbg[f"b{block}.det.dfa_weights"] = d["weights"]
                dbg[f"b{block}.det.dfa_agg"] = d["agg"]
            elif op == "refine":
                det_a, det_cls, det_q = self.det_refine[block](det_f, det_a, det_e, dt)
                if block == 0:
                    det_f, det_a = self.bank_update(self.det_instance_bank, det_f, det_a, det_cls)
                det_e = self.det_anchor_encoder(det_a)
                if block > 0 and tdet_e is not None:
                    tdet_e = det_e[: cfg.det_temporal]
                map_a, map_cls = self.map_refine[block](map_f, map_a, map_e)
                if block == 0:
                    map_f, map_a = self.bank_update(self.map_instance_bank, map_f, map_a, map_cls)
                map_e = self.map_anchor_encoder(map_a)
                if block > 0 and tmap_e is not None:
                    tmap_e = map_e[: cfg.map_temporal]
                dbg[f"b{block}.det.anchor"] = det_a
                dbg[f"b{block}.map.anchor"] = map_a
                t_end = time.perf_counter()
                if block == L - 1:
                    out.update(self.motion(det_f, det_a, det_e, det_cls))
                    self.motion_time = time.perf_counter() - t_end
                self.block_times.append(t_end - t_block)
        for k, v in snaps.items():
            out[k] = torch.stack(v)
        out["det.anchor"] = det_a
        out["det.cls"] = det_cls
        out["det.quality"] = det_q
        out["det.score"] = det_cls.sigmoid().max(dim=-1).values * det_q[:, 0].sigmoid()
        out["det.boxes"] = torch.cat([det_a[:, 0:3], det_a[:, 3:6].exp(),
                                      torch.atan2(det_a[:, 6:7], det_a[:, 7:8]), det_a[:, 8:11]], dim=-1)
        out["det.final_feat"] = det_f
        out["det.final_embed"] = det_e
        out["map.polylines"] = map_a.reshape(cfg.map_queries, cfg.map_points, 2)
        out["map.cls"] = map_cls
        out["map.score"] = map_cls.sigmoid().max(dim=-1).values
        out["map.final_feat"] = map_f
        out["map.final_embed"] = map_e
        self.bank_cache(self.det_instance_bank, det_f, det_a, det_cls, timestamp, l2g)
        self.bank_cache(self.map_instance_bank, map_f, map_a, map_cls, timestamp, l2g)
        return out, dbg

    def motion(self, f, anchor, emb, cls):
        cfg = self.cfg
        ids = cls.argmax(dim=-1)
        ma = self.motion_anchor[ids]  # [N,M,T,2]
        yaw = torch.atan2(anchor[:, 6], anchor[:, 7])
        c, s = torch.cos(yaw)[:, None, None], torch.sin(yaw)[:, None, None]
        rx = ma[..., 0] * c - ma[..., 1] * s
        ry = ma[..., 0] * s + ma[..., 1] * c
        ma = torch.stack([rx, ry], dim=-1)
        q = self.motion_anchor_encoder(gen_sineembed_for_position(ma[:, :, -1], cfg.embed_dims))
        q = q + (f + emb)[:, None]
        mref = self.motion_refine[str(cfg.decoder_layers - 1)]
        mcls = mref.motion_cls_branch(q).squeeze(-1)
        reg = mref.motion_reg_branch(q).reshape(f.shape[0], cfg.motion_modes, cfg.motion_steps, 2)
        traj = reg.cumsum(dim=-2) + anchor[:, None, None, 0:2]
        return {"motion.traj": traj, "motion.cls": mcls,
                "motion.traj_5hz": resample_top1(traj, mcls, anchor[:, 0:2], cfg)}


def resample_top1(traj, mcls, centre, cfg: ModelCfg):
    """Top-1 mode at `motion_interval` steps (t=0: the box centre) linearly onto `traj_dt` steps."""
    best = mcls.argmax(dim=-1)
    n = traj.shape[0]
    pts = torch.cat([centre[:, None], traj[torch.arange(n), best]], dim=1)  # [N,T+1,2]
    out = torch.zeros(n, cfg.traj_steps, 2)
    for j in range(cfg.traj_steps):
        i0, frac = interp_coeff(j, cfg)
        out[:, j] = pts[:, i0] * (1 - frac) + pts[:, i0 + 1] * frac
    return out


def interp_coeff(j: int, cfg: ModelCfg) -> tuple[int, float]:
    """Segment index and fraction (f64 maths) of output step j; clamps beyond the last step."""
    s = j * cfg.traj_dt / cfg.motion_interval  # float64
    s = min(max(s, 0.0), float(cfg.motion_steps))
    i0 = min(int(math.floor(s)), cfg.motion_steps - 1)
    return i0, float(torch.tensor(s - i0, dtype=torch.float32))
