"""Torch reference of the AlignDrive planning graph (parity oracle for `common/model/src/planning`).

Drive-path predictor (the plan half of HiP-AD's unified decoder), agent decode/re-encode,
longitudinal module, hierarchical selection with SparseDrive's collision rescore, and HiP-AD's
PID controller. Every [U] choice is documented in docs/planning-graph.md; state-dict names are
those of the Rust loader (`head.onedecoder_head.` + the names below).
"""

from __future__ import annotations

import math
import time
import tomllib
from collections import deque
from dataclasses import dataclass, field

import torch
import torch.nn as nn

from .config import FPN_LEVELS
from .deformable import Dfa, PolylineKeyPoints
from .layers import AsymmetricFFN, Mha, Scale, gen_sineembed_for_position, lrl

PREFIX = "head.onedecoder_head."
NUM_COMMANDS = 6
NERF_FREQS = 6
STATIC_DIS_THRESH = 0.5
COLLISION_PENALTY = -999.0
EGO_START_YAW = math.pi / 2
DEGENERATE_SEGMENT = 1e-6


@dataclass
class PidCfg:
    turn_kp: float = 1.0
    turn_ki: float = 0.75
    turn_kd: float = 0.0
    turn_n: int = 10
    speed_kp: float = 5.0
    speed_ki: float = 0.5
    speed_kd: float = 1.0
    speed_n: int = 10
    brake_speed: float = 0.4
    brake_ratio: float = 1.1
    clip_delta: float = 0.25
    max_throttle: float = 0.75
    aim_time: float = 1.0
    speed_steps: int = 6
    waypoint_dt: float = 0.2


@dataclass
class PlanCfg:
    """`[model]` sizes the planner needs plus `[planning]` (same names as the Rust config)."""

    embed_dims: int
    num_heads: int
    num_groups: int
    decoder_layers: int
    cameras: int
    image_width: int
    image_height: int
    det_queries: int
    det_classes: int
    map_queries: int
    path_queries: int = 6
    path_waypoints: int = 15
    path_spacing: float = 2.0
    path_temporal: int = 3
    long_anchors: int = 5
    horizon: int = 15
    step_dt: float = 0.2
    long_blocks: int = 6
    agents_top_k: int = 50
    map_top_k: int = 10
    corner_norm: float = 50.0
    score_thresh: float = 0.15
    ego_length: float = 4.89
    ego_width: float = 1.84
    dim_scale: float = 1.1
    all_collide: str = "stop"
    pid: PidCfg = field(default_factory=PidCfg)
    seed: int = 20260101

    @property
    def steps(self) -> int:
        return self.horizon + 1

    def level_hw(self, level: int) -> tuple[int, int]:
        s = 4 << level
        return self.image_height // s, self.image_width // s


def load_plan_config(path: str) -> PlanCfg:
    with open(path, "rb") as f:
        raw = tomllib.load(f)
    m = raw["model"]
    p = dict(raw.get("planning", {}))
    pid = PidCfg(**p.pop("pid", {}))
    keys = ("embed_dims", "num_heads", "num_groups", "decoder_layers", "cameras", "image_width",
            "image_height", "det_queries", "det_classes", "map_queries")
    return PlanCfg(**{k: m[k] for k in keys}, **p, pid=pid,
                   seed=int(raw.get("weights", {}).get("seed", 20260101)))


# --------------------------------------------------------------------------- op indices
def plan_op_indices(layers: int) -> list[dict[str, int]]:
    """Per block, the `layers.i` index of each op the plan queries use (HiP-AD operation_order)."""
    out = [dict(inter_gnn=2, norm1=3, ffn=7, norm2=8)]
    for b in range(1, layers):
        base = 11 + 12 * (b - 1)
        out.append(dict(temp_gnn=base + 1, inter_gnn=base + 3, norm1=base + 4, ffn=base + 8, norm2=base + 9))
    return out


# --------------------------------------------------------------------------- encodings
def pos2posemb1d(pos: torch.Tensor, n: int) -> torch.Tensor:
    """HiP-AD pos2posemb1d on scalars `pos[...]` -> [..., n] (interleaved sin/cos)."""
    dim_t = torch.arange(n, dtype=torch.float32)
    dim_t = 10000 ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / n)
    x = (pos * (2 * math.pi))[..., None] / dim_t
    return torch.stack((x[..., 0::2].sin(), x[..., 1::2].cos()), dim=-1).flatten(-2)


def nerf(x: torch.Tensor, freqs: int = NERF_FREQS) -> torch.Tensor:
    """nerf_positional_encoding(include_input=False): cat_k [sin(2^k x), cos(2^k x)] over the last dim."""
    enc = []
    for k in range(freqs):
        f = float(2.0 ** k)
        enc += [torch.sin(x * f), torch.cos(x * f)]
    return torch.cat(enc, dim=-1)


def mha_batched(mha: Mha, query, key, value, query_pos=None, key_pos=None, attn_mask=None):
    """MultiheadFlashAttention over a batch of sequences [B, n, C] (residual on the query)."""
    q = query if query_pos is None else query + query_pos
    k = key if key_pos is None else key + key_pos
    out, _ = mha.attn(q, k, value, attn_mask=attn_mask, need_weights=False)
    return query + out


# --------------------------------------------------------------------------- geometry
def path_vertices(path: torch.Tensor) -> torch.Tensor:
    """[..., W, 2] waypoints -> [..., W+1, 2] with the ego origin (0, 0) prepended."""
    return torch.cat([torch.zeros_like(path[..., :1, :]), path], dim=-2)


def interp_along(verts: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Point at arc length `s` on the polyline `verts` [V, 2]; s [...] -> [..., 2].

    Piecewise linear by the polyline's own arc length; below 0 and beyond the end it extrapolates
    along the first / last segment; a degenerate segment (< 1e-6 m) yields its start vertex.
    """
    d = verts[1:] - verts[:-1]
    seg = torch.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])  # [V-1]
    cum = torch.cumsum(seg, dim=0)  # cum[i] = arc length at vertex i+1
    nseg = seg.shape[0]
    # segment j (1-based) = 1 + #{i in 1..V-2 : cum_vertex[i] <= s}
    j = (cum[None, : nseg - 1] <= s.reshape(-1, 1)).sum(dim=1)  # 0-based segment index
    start = torch.cat([torch.zeros(1), cum])[j]
    length = seg[j]
    p0, dd = verts[j], d[j]
    frac = (s.reshape(-1) - start) / torch.where(length > DEGENERATE_SEGMENT, length, torch.ones_like(length))
    frac = torch.where(length > DEGENERATE_SEGMENT, frac, torch.zeros_like(frac))
    p = torch.stack([p0[:, 0] + frac * dd[:, 0], p0[:, 1] + frac * dd[:, 1]], dim=-1)
    return p.reshape(*s.shape, 2)


def traj_yaw(traj: torch.Tensor, start_yaw: torch.Tensor) -> torch.Tensor:
    """SparseDrive get_yaw: [N, T, 2] -> [N, T]; central differences, backward at the end,
    `start_yaw` at step 0, and `start_yaw` everywhere when the end is < 0.5 m from the start."""
    n, t, _ = traj.shape
    yaw = torch.zeros(n, t)
    yaw[:, 1:-1] = torch.atan2(traj[:, 2:, 1] - traj[:, :-2, 1], traj[:, 2:, 0] - traj[:, :-2, 0])
    yaw[:, -1] = torch.atan2(traj[:, -1, 1] - traj[:, -2, 1], traj[:, -1, 0] - traj[:, -2, 0])
    yaw[:, 0] = start_yaw
    e = traj[:, -1] - traj[:, 0]
    static = torch.sqrt(e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1]) < STATIC_DIS_THRESH
    return torch.where(static[:, None], start_yaw[:, None].expand(n, t), yaw)


def bev_corners(centre, yaw, w, l):
    """Bottom corners [0, 3, 7, 4] of box3d_to_corners: [..., 4, 2]; w lies along the heading."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    ox = torch.tensor([-0.5, -0.5, 0.5, 0.5])
    oy = torch.tensor([-0.5, 0.5, 0.5, -0.5])
    lx = w[..., None] * ox
    ly = l[..., None] * oy
    x = c[..., None] * lx - s[..., None] * ly + centre[..., None, 0]
    y = s[..., None] * lx + c[..., None] * ly + centre[..., None, 1]
    return torch.stack([x, y], dim=-1)


def corners_in_box(b1, b2):
    """Any bottom corner of b2 inside b1 (|x| <= w1/2, |y| <= l1/2 in b1's frame); boxes [..., 5]
    = (x, y, w, l, yaw)."""
    c, s = torch.cos(-b1[..., 4]), torch.sin(-b1[..., 4])
    dx, dy = b2[..., 0] - b1[..., 0], b2[..., 1] - b1[..., 1]
    cx = dx * c - dy * s
    cy = dx * s + dy * c
    corners = bev_corners(torch.stack([cx, cy], dim=-1), b2[..., 4] - b1[..., 4], b2[..., 2], b2[..., 3])
    hw, hl = b1[..., 2:3] / 2, b1[..., 3:4] / 2
    inside = (corners[..., 0] <= hw) & (corners[..., 0] >= -hw) & (corners[..., 1] <= hl) & (corners[..., 1] >= -hl)
    return inside.any(dim=-1)


def check_collision(b1, b2):
    return corners_in_box(b1, b2) | corners_in_box(b2, b1)


# --------------------------------------------------------------------------- modules
class AttnOp(nn.Module):
    """`layers.i` entry holding only the plan's sub-attention(s) `attns.j`."""

    def __init__(self, c, heads, j):
        super().__init__()
        self.attns = nn.ModuleDict({str(j): Mha(c, heads)})


class PathBank(nn.Module):
    def __init__(self, n, dims):
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(n, dims))


class PathEncoder(nn.Module):
    def __init__(self, c, n_in):
        super().__init__()
        self.pos_fc = nn.Sequential(*lrl(c, 1, 2, n_in))

    def forward(self, a):
        return self.pos_fc(a)


class PathRefine(nn.Module):
    def __init__(self, c, n_out):
        super().__init__()
        self.plan_reg_branch = nn.Sequential(*lrl(c, 2, 2), nn.Linear(c, n_out), Scale(n_out))
        self.plan_cls_branch = nn.Sequential(*lrl(c, 1, 2), nn.Linear(c, 1))


class LongBank(nn.Module):
    def __init__(self, m, steps, c):
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(m, steps))
        self.instance_feature = nn.Parameter(torch.zeros(m, steps, c))


class LongBlock(nn.Module):
    """Ops 0 path attn, 1 LN, 2 agent attn, 3 LN, 4 map attn, 5 LN, 6 causal self attn, 7 LN, 8 FFN, 9 LN."""

    def __init__(self, c, heads, steps):
        super().__init__()
        self.path_encoder = nn.Sequential(*lrl(c, 1, 2, 2 * steps))
        mods = {}
        for j in (0, 2, 4, 6):
            mods[str(j)] = Mha(c, heads)
        for j in (1, 3, 5, 7, 9):
            mods[str(j)] = nn.LayerNorm(c)
        mods["8"] = LongFfn(c)
        self.layers = nn.ModuleDict(mods)


class LongFfn(nn.Module):
    """AsymmetricFFN with in == out == C (identity path), ff = 2C (SparseDrive motion head)."""

    def __init__(self, c):
        super().__init__()
        self.pre_norm = nn.LayerNorm(c)
        self.layers = nn.Sequential(nn.Sequential(nn.Linear(c, 2 * c), nn.ReLU()), nn.Linear(2 * c, c))

    def forward(self, x):
        x = self.pre_norm(x)
        return x + self.layers(x)


class LongRefine(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.ref_encoder = nn.Sequential(*lrl(c, 1, 2, c))
        self.reg_branch = nn.Sequential(*lrl(c, 2, 2), nn.Linear(c, 1), Scale(1))
        self.cls_branch = nn.Sequential(*lrl(c, 1, 2), nn.Linear(c, 1))


class PlanningHead(nn.Module):
    """The planning modules under `head.onedecoder_head`."""

    def __init__(self, cfg: PlanCfg):
        super().__init__()
        self.cfg = cfg
        c, h, L, W, S = cfg.embed_dims, cfg.num_heads, cfg.decoder_layers, cfg.path_waypoints, cfg.steps
        self.ops = plan_op_indices(L)
        layers = {}
        for b, ops in enumerate(self.ops):
            if b > 0:
                layers[str(ops["temp_gnn"])] = AttnOp(c, h, 2)
            layers[str(ops["inter_gnn"])] = AttnOp(c, h, 0)
            layers[str(ops["norm1"])] = nn.LayerNorm(c)
            layers[str(ops["norm2"])] = nn.LayerNorm(c)
            layers[str(ops["ffn"])] = AsymmetricFFN(2 * c, 4 * c, c)
        self.layers = nn.ModuleDict(layers)
        self.plan_instance_bank = PathBank(cfg.path_queries, 2 * W)
        self.plan_feature_encoder = nn.Sequential(
            nn.Conv2d(c, c, 3, stride=1, padding=1, bias=False), nn.BatchNorm2d(c),
            nn.Conv2d(c, c, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(c), nn.ReLU())
        h32, w32 = cfg.level_hw(FPN_LEVELS - 1)
        self.pool_kernel = (max(h32 // 2, 1), max(w32 // 2, 1))
        self.plan_anchor_encoder = PathEncoder(c, 2 * W)
        self.command_embed_encoder = nn.Sequential(*lrl(c, 2, 1, NUM_COMMANDS), nn.Linear(c, c))
        self.target_point_encoder = nn.Sequential(*lrl(c, 2, 1, c), nn.Linear(c, c))
        self.plan_deformable = nn.ModuleList([
            Dfa(c, cfg.num_groups, FPN_LEVELS, PolylineKeyPoints(c, W), W * 15, False) for _ in range(L)])
        self.plan_refine = nn.ModuleList([PathRefine(c, 2 * W) for _ in range(L)])
        self.agent_corner_encoder = nn.Sequential(*lrl(c, 1, 2, 8 * 2 * NERF_FREQS))
        self.agent_cat_encoder = nn.Sequential(*lrl(c, 1, 2, cfg.det_classes * 2 * NERF_FREQS))
        self.long_instance_bank = LongBank(cfg.long_anchors, S, c)
        self.long_anchor_encoder = nn.Sequential(*lrl(c, 1, 2, c))
        self.long_temporal_embed = nn.Embedding(S, c)
        self.long_blocks = nn.ModuleList([LongBlock(c, h, S) for _ in range(cfg.long_blocks)])
        self.long_refine = nn.ModuleList([LongRefine(c) for _ in range(cfg.long_blocks)])
        self.reset()

    def reset(self):
        self.mem_feat = None
        self.mem_embed = None

    # ------------------------------------------------------------------ drive path
    def ego_feature(self, front_s32: torch.Tensor) -> torch.Tensor:
        """plan_feature_encoder on the FRONT camera's stride-32 map [C,H,W]; top-left pool window."""
        y = self.plan_feature_encoder(front_s32[None])[0]
        kh, kw = self.pool_kernel
        return y[:, :kh, :kw].mean(dim=(1, 2))

    def condition(self, command, target_point):
        c = self.cfg.embed_dims
        cmd = self.command_embed_encoder(command[None])[0]
        tp = self.target_point_encoder(gen_sineembed_for_position(target_point[None], c))[0]
        return cmd + tp

    def drive_path(self, p, dbg):
        """Returns paths [L,N,2W], scores [L,N], final feature [N,C] and embedding [N,C]."""
        cfg = self.cfg
        n = cfg.path_queries
        # wall time per block for bench_planning.py, split like Rust's `DrivePath::block_times`
        # (block 0 includes the query construction, block b > 0 the previous re-encode)
        self.path_block_times = []
        clock = time.perf_counter()
        cond = self.condition(p["command"], p["target_point"])
        f = self.ego_feature(p["features"][FPN_LEVELS - 1][0])[None].expand(n, -1).clone()
        anchor = self.plan_instance_bank.anchor.detach().clone()
        emb = self.plan_anchor_encoder(anchor) + cond
        paths, scores = [], []
        for b, ops in enumerate(self.ops):
            if b > 0:
                m = self.layers[str(ops["temp_gnn"])].attns["2"]
                if self.mem_feat is None:
                    f = m(f, None, None, query_pos=emb)
                else:
                    f = m(f, self.mem_feat, self.mem_feat, query_pos=emb, key_pos=self.mem_embed)
                dbg[f"b{b}.path.temp"] = f
            keys = torch.cat([p["det.layer_feat"][b], p["map.layer_feat"][b]], dim=0)
            kpos = torch.cat([p["det.layer_embed"][b], p["map.layer_embed"][b]], dim=0)
            f = self.layers[str(ops["inter_gnn"])].attns["0"](f, keys, keys, query_pos=emb, key_pos=kpos)
            dbg[f"b{b}.path.inter"] = f
            f = self.layers[str(ops["norm1"])](f)
            g = self.plan_deformable[b](f, anchor, emb, p["features"], p["projection"], p["image_wh"])
            dbg[f"b{b}.path.dfa"] = g
            f = self.layers[str(ops["norm2"])](self.layers[str(ops["ffn"])](g))
            dbg[f"b{b}.path.feat"] = f
            ref = self.plan_refine[b]
            q = f + emb
            anchor = anchor + ref.plan_reg_branch(q)
            score = ref.plan_cls_branch(q)[:, 0]
            emb = self.plan_anchor_encoder(anchor) + cond
            paths.append(anchor)
            scores.append(score)
            now = time.perf_counter()
            self.path_block_times.append(now - clock)
            clock = now
        k = cfg.path_temporal
        if k > 0:
            idx = torch.tensor(sorted(range(n), key=lambda i: (-float(scores[-1][i]), i))[:k])
            self.mem_feat, self.mem_embed = f[idx].clone(), emb[idx].clone()
        return torch.stack(paths), torch.stack(scores), f, emb

    # ------------------------------------------------------------------ agents
    def agent_embed(self, p, dbg):
        """Top-K agents -> corners [K,S,8] -> E_a [S,K,C] (paper eq.: MLP_corner + MLP_cat)."""
        cfg = self.cfg
        k = cfg.agents_top_k
        score = p["det.score"]
        idx = torch.tensor(sorted(range(score.shape[0]), key=lambda i: (-float(score[i]), i))[:k])
        boxes = p["det.boxes"][idx]
        traj = p["motion.traj_5hz"][idx]  # [K,S,2]
        yaw = traj_yaw(traj, boxes[:, 6])
        corners = bev_corners(traj, yaw, boxes[:, None, 3].expand_as(yaw), boxes[:, None, 4].expand_as(yaw))
        corners = corners.reshape(k, cfg.steps, 8)
        dbg["agents.index"] = idx.to(torch.int64)
        dbg["agents.corners"] = corners
        e_corner = self.agent_corner_encoder(nerf(corners / cfg.corner_norm))  # [K,S,C]
        onehot = torch.nn.functional.one_hot(p["det.cls"][idx].argmax(dim=-1), cfg.det_classes).float()
        e_cat = self.agent_cat_encoder(nerf(onehot))  # [K,C]
        e = e_corner + e_cat[:, None]
        dbg["agents.embed"] = e.permute(1, 0, 2)
        return e.permute(1, 0, 2).contiguous()

    # ------------------------------------------------------------------ longitudinal
    def longitudinal(self, paths, path_feat, path_emb, agents, p, dbg):
        """Returns displacements [K,N,M,S] and scores [K,N,M]."""
        cfg = self.cfg
        n, m, s, c = cfg.path_queries, cfg.long_anchors, cfg.steps, cfg.embed_dims
        # per block, split like Rust's `Longitudinal::block_times` (block 0 includes the init)
        self.long_block_times = []
        clock = time.perf_counter()
        verts = path_vertices(paths.reshape(n, cfg.path_waypoints, 2))
        a = self.long_instance_bank.anchor[None].expand(n, m, s).clone()
        q = (self.long_instance_bank.instance_feature[None] + path_feat[:, None, None]
             + self.long_anchor_encoder(pos2posemb1d(a, c)))
        ms = cfg.map_top_k
        mscore = p["map.score"]
        midx = torch.tensor(sorted(range(mscore.shape[0]), key=lambda i: (-float(mscore[i]), i))[:ms])
        map_f, map_e = p["map.final_feat"][midx], p["map.final_embed"][midx]
        pe = self.long_temporal_embed.weight
        causal = torch.triu(torch.ones(s, s, dtype=torch.bool), diagonal=1)
        disps, scores = [], []
        for kb, (blk, ref) in enumerate(zip(self.long_blocks, self.long_refine)):
            pts = torch.stack([interp_along(verts[i], a[i]) for i in range(n)])  # [N,M,S,2]
            dbg[f"l{kb}.points"] = pts
            fl = blk.path_encoder(pts.reshape(n, m, 2 * s))[:, :, None].expand(n, m, s, c)
            L = blk.layers
            q = mha_batched(L["0"], q.reshape(1, -1, c), path_feat[None], path_feat[None],
                            query_pos=fl.reshape(1, -1, c), key_pos=path_emb[None]).reshape(n, m, s, c)
            q = L["1"](q)
            qt = q.permute(2, 0, 1, 3).reshape(s, n * m, c)
            qt = mha_batched(L["2"], qt, agents, agents)
            q = L["3"](qt.reshape(s, n, m, c).permute(1, 2, 0, 3))
            q = mha_batched(L["4"], q.reshape(1, -1, c), map_f[None], map_f[None],
                            key_pos=map_e[None]).reshape(n, m, s, c)
            q = L["5"](q)
            qs = q.reshape(n * m, s, c)
            qs = mha_batched(L["6"], qs, qs, qs, query_pos=pe[None], key_pos=pe[None], attn_mask=causal)
            q = L["7"](qs.reshape(n, m, s, c))
            q = L["9"](L["8"](q))
            dbg[f"l{kb}.feat"] = q
            delta = ref.reg_branch(q + ref.ref_encoder(gen_sineembed_for_position(pts, c)))[..., 0]
            a = a + delta
            score = ref.cls_branch(q.mean(dim=2))[..., 0]
            disps.append(a)
            scores.append(score)
            now = time.perf_counter()
            self.long_block_times.append(now - clock)
            clock = now
        return torch.stack(disps), torch.stack(scores)

    # ------------------------------------------------------------------ selection
    def select(self, paths, path_scores, disps, long_scores, p, dbg):
        cfg = self.cfg
        nsel = int(torch.argmax(path_scores))  # first maximum
        verts = path_vertices(paths[nsel].reshape(cfg.path_waypoints, 2))
        disp = disps[nsel]  # [M,S]
        traj = interp_along(verts, disp)  # [M,S,2]
        m, s = disp.shape
        ego_yaw = traj_yaw(traj, torch.full((m,), EGO_START_YAW))
        ego = torch.stack([traj[..., 0], traj[..., 1],
                           torch.full((m, s), cfg.ego_length * cfg.dim_scale),
                           torch.full((m, s), cfg.ego_width * cfg.dim_scale), ego_yaw], dim=-1)
        conf = p["det.cls"].sigmoid().max(dim=-1).values
        keep = torch.nonzero(conf >= cfg.score_thresh)[:, 0]
        col = torch.zeros(m, dtype=torch.bool)
        if keep.numel() > 0:
            boxes = p["det.boxes"][keep]
            atraj = p["motion.traj_5hz"][keep]
            ayaw = traj_yaw(atraj, boxes[:, 6])
            na = keep.numel()
            agent = torch.stack([atraj[..., 0], atraj[..., 1], boxes[:, None, 3].expand(na, s),
                                 boxes[:, None, 4].expand(na, s), ayaw], dim=-1)  # [A,S,5]
            e = ego[:, None, 1:].expand(m, na, s - 1, 5)
            g = agent[None, :, 1:].expand(m, na, s - 1, 5)
            col = check_collision(e, g).flatten(1).any(dim=1)
        all_col = bool(col.all())
        scores = long_scores[nsel].clone()
        if not all_col:
            scores = scores + col.float() * COLLISION_PENALTY
        msel = int(torch.argmax(scores))
        stop = all_col and cfg.all_collide == "stop"
        out_traj = torch.zeros(s, 2) if stop else traj[msel]
        out_disp = torch.zeros(s) if stop else disp[msel]
        dbg["select.collide"] = col.to(torch.int64)
        return dict(path_index=nsel, anchor_index=msel, all_collide=all_col, stopped=stop,
                    rescored=scores, trajectory=out_traj, displacement=out_disp,
                    path=paths[nsel])

    @torch.no_grad()
    def forward_frame(self, p):
        """One frame of planning from perception outputs `p`; returns (outputs, debug)."""
        dbg = {}
        paths, pscores, pf, pe = self.drive_path(p, dbg)
        agents = self.agent_embed(p, dbg)
        disps, lscores = self.longitudinal(paths[-1], pf, pe, agents, p, dbg)
        sel = self.select(paths[-1], pscores[-1], disps[-1], lscores[-1], p, dbg)
        out = {"path.paths": paths, "path.scores": pscores, "path.final_feat": pf, "path.final_embed": pe,
               "long.displacements": disps, "long.scores": lscores, "agents.embed": agents}
        return out, sel, dbg


class PidLoop:
    """HiP-AD's PID.step: a window of n errors pre-filled with zeros; I = mean, D = e[-1]-e[-2]."""

    def __init__(self, kp, ki, kd, n):
        self.kp, self.ki, self.kd = kp, ki, kd
        self.window = deque([0.0] * n, maxlen=n)

    def step(self, e):
        self.window.append(e)
        w = torch.tensor(list(self.window), dtype=torch.float32)
        integral = float(w.mean())
        deriv = float(w[-1] - w[-2])
        return float(torch.tensor(self.kp * e + self.ki * integral + self.kd * deriv, dtype=torch.float32))


class PidController:
    """Steer from the chosen path (aim point), speed from the displacements; see docs."""

    def __init__(self, cfg: PidCfg):
        self.cfg = cfg
        self.reset()

    def reset(self):
        c = self.cfg
        self.turn = PidLoop(c.turn_kp, c.turn_ki, c.turn_kd, c.turn_n)
        self.speed = PidLoop(c.speed_kp, c.speed_ki, c.speed_kd, c.speed_n)

    def step(self, disp: torch.Tensor, path: torch.Tensor, speed: float):
        c = self.cfg
        f32 = lambda v: float(torch.tensor(v, dtype=torch.float32))  # noqa: E731
        if not (math.isfinite(speed) and bool(torch.isfinite(disp).all()) and bool(torch.isfinite(path).all())):
            return dict(throttle=0.0, brake=1.0, steer=0.0, desired_speed=0.0)
        k = c.speed_steps
        desired = f32(float(((disp[1:k + 1] - disp[:k]) / c.waypoint_dt).mean()))
        wp = path.reshape(-1, 2)
        aim_dist = f32(speed * c.aim_time)
        best = 1e5
        aim = wp[0]
        for i in range(wp.shape[0] - 1):
            mid = (wp[i + 1] + wp[i]) / 2
            norm = f32(math.sqrt(float(mid[0] * mid[0] + mid[1] * mid[1])))
            if abs(aim_dist - best) > abs(aim_dist - norm):
                aim, best = wp[i], norm
        angle = f32(math.degrees(math.pi / 2 - math.atan2(float(aim[1]), float(aim[0]))) / 90)
        steer = min(max(self.turn.step(angle), -1.0), 1.0)
        brake = desired < c.brake_speed or desired <= 0 or speed / desired > c.brake_ratio
        delta = min(max(f32(desired - speed), 0.0), c.clip_delta)
        throttle = min(max(self.speed.step(delta), 0.0), c.max_throttle)
        if brake:
            throttle = 0.0
        brake_v = 1.0 if brake else 0.0
        if brake_v < 0.05:
            brake_v = 0.0
        if throttle > brake_v:
            brake_v = 0.0
        return dict(throttle=throttle, brake=brake_v, steer=steer, desired_speed=desired)


class Head(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.onedecoder_head = PlanningHead(cfg)


class Planning(nn.Module):
    """Top level so that state-dict names carry `head.onedecoder_head.`."""

    def __init__(self, cfg: PlanCfg):
        super().__init__()
        self.cfg = cfg
        self.head = Head(cfg)

    def load_weights(self, path: str, other=None) -> dict[str, int]:
        """Strict load of the planning subset of the one (perception + planning) checkpoint.

        `other`: the perception stage's key names (allowed in the file; `None` ignores every
        tensor planning does not own); see `checkpoint.load_subset`.
        """
        from .checkpoint import load_subset
        return load_subset(self, path, other=other)
