"""The official det and map heads (`head.det_head`, `head.map_head`): both are a
`Sparse4DHead` (`models/detection3d/detection3d_head.py`) with their own op list, run one layer
and one stage at a time by `UnifiedHead.forward` (see model.py).

Layer l's ops are split at its `deformable` op: stage 0 = the ops before it, stage 1 = the ops
from it on (`Sparse4DHead.forward_one_layer(stage=...)`). Indices into `layers` are global over
the flattened op list, exactly as the official `ModuleList` (ops without a module, the map's
`temp_gnn`, hold `None` and are skipped).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .bank import DetBank, MapBank
from .config import DET_FIX_SCALE, FPN_LEVELS, TRAJ_STEPS, ModelCfg
from .deformable import BoxKeyPoints, Dfa, PolylineKeyPoints
from .layers import AsymmetricFFN, Mha, Scale, lrl

LAYER_DET = ["temp_gnn", "gnn", "norm", "deformable", "ffn", "norm", "refine"]


def det_op_order(layers: int) -> list[list[str]]:
    """`det_head.operation_order`: layer 0 = deformable, ffn, norm, refine; then LAYER_DET."""
    return [["deformable", "ffn", "norm", "refine"]] + [list(LAYER_DET) for _ in range(layers - 1)]


def map_op_order(layers: int) -> list[list[str]]:
    """`map_head.operation_order`: layer 0 = gnn, norm, deformable, ffn, norm, refine; then
    LAYER_DET, whose `temp_gnn` has no module (`temp_graph_model=None`)."""
    return [["gnn", "norm", "deformable", "ffn", "norm", "refine"]] + [list(LAYER_DET) for _ in range(layers - 1)]


class BoxEncoder(nn.Module):
    """SparseBox3DEncoder, `mode='cat'`, no output_fc: pos(3) size(3) yaw(2) vel(3) branches,
    lrl(d, 1, 4) each, d = [C/2, C/8, C/8, C/4] (the SOTA [128, 32, 32, 64])."""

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
    """SparsePoint3DEncoder: pos_fc = lrl(C, 1, 2) on the flat polyline (metres)."""

    def __init__(self, c, n_in):
        super().__init__()
        self.pos_fc = nn.Sequential(*lrl(c, 1, 2, n_in))

    def forward(self, a):
        return self.pos_fc(a)


class BoxRefine(nn.Module):
    """SparseBox3DRefinementModule (`refine_yaw=True`, quality, `with_traj=True`).

    X..COS_YAW residual on `layers(f + e)`; velocity = out[VX:] / dt + anchor[VX:] with the det
    bank's own time interval; cls on f; quality on f + e; `traj_layers(f)` -> [N, T, 2] per-step
    displacements (single mode, official 6 steps at 2 Hz)."""

    def __init__(self, c, ncls, traj_steps):
        super().__init__()
        self.traj_steps = traj_steps
        self.layers = nn.Sequential(*lrl(c, 2, 2), nn.Linear(c, 11), Scale(11))
        self.cls_layers = nn.Sequential(*lrl(c, 1, 2), nn.Linear(c, ncls))
        self.quality_layers = nn.Sequential(*lrl(c, 1, 2), nn.Linear(c, 2))
        self.traj_layers = nn.Sequential(*lrl(c, 2, 2), nn.Linear(c, 2 * traj_steps))

    def forward(self, f, anchor, emb, dt):
        feat = f + emb
        out = self.layers(feat)
        pos = out[:, :8] + anchor[:, :8]
        vel = out[:, 8:] / dt + anchor[:, 8:]
        traj = self.traj_layers(f).reshape(f.shape[0], self.traj_steps, 2)
        return torch.cat([pos, vel], dim=-1), self.cls_layers(f), self.quality_layers(feat), traj


class PolylineRefine(nn.Module):
    """SparsePoint3DRefinementModule: `layers(f + e) + anchor`, cls on f."""

    def __init__(self, c, n_out, ncls):
        super().__init__()
        self.layers = nn.Sequential(*lrl(c, 2, 2), nn.Linear(c, n_out), Scale(n_out))
        self.cls_layers = nn.Sequential(*lrl(c, 1, 2), nn.Linear(c, ncls))

    def forward(self, f, anchor, emb, dt):
        return self.layers(f + emb) + anchor, self.cls_layers(f), None, None


class SparseHead(nn.Module):
    """One `Sparse4DHead` (det or map). `state` is the official per-head feature dict."""

    def __init__(self, cfg: ModelCfg, kind: str):
        super().__init__()
        c, heads, L = cfg.embed_dims, cfg.num_heads, cfg.decoder_layers
        self.cfg, self.kind = cfg, kind
        self.decouple = kind == "det"  # det: decouple_attn=True, map: False
        self.op_layers = det_op_order(L) if kind == "det" else map_op_order(L)
        if kind == "det":
            self.instance_bank = DetBank(cfg)
            self.anchor_encoder = BoxEncoder(c)
        else:
            self.instance_bank = MapBank(cfg)
            self.anchor_encoder = PointEncoder(c, 2 * cfg.map_points)
        mods: list[nn.Module | None] = []
        for op in (op for layer in self.op_layers for op in layer):
            if op in ("gnn", "temp_gnn"):
                if kind == "det":
                    mods.append(Mha(2 * c, heads))  # decoupled: query [f ‖ e]
                else:
                    mods.append(Mha(c, heads) if op == "gnn" else None)
            elif op == "norm":
                mods.append(nn.LayerNorm(c))
            elif op == "ffn":
                mods.append(AsymmetricFFN(2 * c, cfg.ffn_dims, c))
            elif op == "deformable":
                if kind == "det":
                    kps = BoxKeyPoints(c, len(DET_FIX_SCALE), cfg.det_learnable_points)
                    mods.append(Dfa(c, cfg.num_groups, FPN_LEVELS, kps, cfg.det_points))
                else:
                    mods.append(Dfa(c, cfg.num_groups, FPN_LEVELS, PolylineKeyPoints(c, cfg.map_points), cfg.map_kps))
            elif op == "refine":
                if kind == "det":
                    mods.append(BoxRefine(c, cfg.det_classes, TRAJ_STEPS))
                else:
                    mods.append(PolylineRefine(c, 2 * cfg.map_points, cfg.map_classes))
        self.layers = nn.ModuleList(mods)
        if self.decouple:
            self.fc_before = nn.Linear(c, 2 * c, bias=False)
            self.fc_after = nn.Linear(2 * c, c, bias=False)

    # ------------------------------------------------------------------ frame
    def begin(self, timestamp: float, l2g: torch.Tensor) -> dict:
        """`get_feature`: bank get (projection of the cached instances) and anchor encoding."""
        s = self.instance_bank.get(timestamp, l2g)
        s["anchor_embed"] = self.anchor_encoder(s["anchor"])
        # `prepare_anchors`: the temporal anchor embedding is encoded ONCE from the projected
        # cached anchors; UnifiedHead re-reads it from this dict for every layer.
        s["temp_anchor_embed"] = (self.anchor_encoder(s["temp_anchor"])
                                  if s["temp_anchor"] is not None else None)
        s.update(prediction=[], classification=[], quality=[], traj=[])
        return s

    def end(self, s: dict, timestamp: float, l2g: torch.Tensor) -> None:
        """`update_instance_bank_and_output`: caches the final instances."""
        self.instance_bank.cache(s["instance_feature"], s["anchor"], s["classification"][-1], timestamp, l2g)

    # -------------------------------------------------------------- attention
    def graph_model(self, i, query, key=None, value=None, query_pos=None, key_pos=None):
        """`Sparse4DHead.graph_model`: with `decouple_attn`, q = [f ‖ e], k = [k ‖ k_pos],
        v = fc_before(value) (a missing value stays missing: the MHA then uses the 2C key),
        out = fc_after(q + MHA)."""
        if self.decouple:
            query = torch.cat([query, query_pos], dim=-1)
            if key is not None:
                key = torch.cat([key, key_pos], dim=-1)
            query_pos = key_pos = None
            if value is not None:
                value = self.fc_before(value)
            return self.fc_after(self.layers[i](query, key, value, query_pos=query_pos, key_pos=key_pos))
        return self.layers[i](query, key, value, query_pos=query_pos, key_pos=key_pos)

    # ------------------------------------------------------------------ layer
    def run(self, layer: int, stage: int, s: dict, feats, proj, image_wh, dbg: dict) -> None:
        """`forward_one_layer(layer_index=layer, stage=stage)` on the state dict `s` (in place)."""
        ops = self.op_layers[layer]
        split = ops.index("deformable")
        start = sum(len(x) for x in self.op_layers[:layer]) + (split if stage == 1 else 0)
        ops = ops[:split] if stage == 0 else ops[split:]
        f, anchor, emb = s["instance_feature"], s["anchor"], s["anchor_embed"]
        tag = f"l{layer}.{self.kind}"
        for j, op in enumerate(ops):
            i = start + j
            m = self.layers[i]
            if m is None:
                continue
            if op == "temp_gnn":
                f = self.graph_model(i, f, s["temp_instance_feature"], s["temp_instance_feature"],
                                     query_pos=emb, key_pos=s["temp_anchor_embed"])
            elif op == "gnn":
                f = self.graph_model(i, f, value=f, query_pos=emb)
            elif op in ("norm", "ffn"):
                f = m(f)
            elif op == "deformable":
                d = {}
                f = m(f, anchor, emb, feats, proj, image_wh, debug=d)
                if self.kind == "det":
                    dbg[f"{tag}.kp"] = d["kp"]
            elif op == "refine":
                anchor, cls, qt, traj = m(f, anchor, emb, s["time_interval"])
                # appended BEFORE the bank update below: classification[0] / prediction[0]
                # keep the pre-update row order (official forward_one_layer, op `refine`).
                s["prediction"].append(anchor)
                s["classification"].append(cls)
                s["quality"].append(qt)
                s["traj"].append(traj)
                dbg[f"{tag}.anchor"], dbg[f"{tag}.cls"] = anchor, cls
                if qt is not None:
                    dbg[f"{tag}.quality"], dbg[f"{tag}.traj"] = qt, traj
                if len(s["prediction"]) == 1:  # num_single_frame_decoder = 1
                    f, anchor = self.instance_bank.update(f, anchor, cls)
                emb = self.anchor_encoder(anchor)
                # The official code then replaces a LOCAL `temp_anchor_embed` by
                # anchor_embed[:, :num_temp]; UnifiedHead never reads it back, so the cached
                # embedding in `s` stays in use (no-op here on purpose).
                dbg[f"{tag}.embed"] = emb
        s["instance_feature"], s["anchor"], s["anchor_embed"] = f, anchor, emb
        if stage == 0 and layer >= 1:
            dbg[f"{tag}.stage0"] = f
