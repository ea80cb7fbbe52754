"""The perception half of the official `QueryFusion` (`models/unified_head.py`), layers 1..L-1.

Owned here: `agent_cross_map` + `agent_cross_map_norm` (`head.fusion_model.layers.{6(b-1)+4,
6(b-1)+5}`), and the selections the plan's `temp_cross_gnn` / `cross_gnn` read, exported as the
`fusion.*` tensors of CONTRACT.md (the drive-path process owns the other fusion ops; their
`ModuleList` slots are `None` here so the indices stay the official ones).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import ModelCfg
from .layers import Mha, topk_indices

FUSION_OPS = ["temp_cross_gnn", "temp_cross_norm", "cross_gnn", "cross_norm", "agent_cross_map",
              "agent_cross_map_norm"]


def polyline_distance(anchor: torch.Tensor, points: int) -> torch.Tensor:
    """`QueryFusion.get_distance` for the map: ‖mean of the polyline's points‖ (the official
    reshape hard-codes 20 points, the SOTA `num_sample`)."""
    return anchor.reshape(anchor.shape[0], points, 2).mean(dim=-2).norm(dim=-1)


class PerceptionFusion(nn.Module):
    """`head.fusion_model` restricted to the perception-owned ops."""

    def __init__(self, cfg: ModelCfg):
        super().__init__()
        self.cfg = cfg
        c = cfg.embed_dims
        mods: list[nn.Module | None] = []
        for _ in range(1, cfg.decoder_layers):  # layer 0 has no fusion ops
            for op in FUSION_OPS:
                if op == "agent_cross_map":
                    mods.append(Mha(c, cfg.num_heads))
                elif op == "agent_cross_map_norm":
                    mods.append(nn.LayerNorm(c))
                else:
                    mods.append(None)  # the drive-path process's
        self.layers = nn.ModuleList(mods)

    def temporal(self, det: dict) -> dict:
        """`temp_cross_gnn`'s selection: top-`plan_num_det` of the det bank's cached instances by
        the confidence `get` returned; key = cached feature, key_pos = value = embedding of the
        projected cached anchor, distance = ‖xy‖ of the projected anchor. Without memory the plan
        self-attends with zero distances (`fusion.temp_valid` = 0, the rest zeros)."""
        k, c = self.cfg.plan_num_det, self.cfg.embed_dims
        if det["temp_instance_feature"] is None:
            return {"fusion.temp_feat": torch.zeros(k, c), "fusion.temp_embed": torch.zeros(k, c),
                    "fusion.temp_dist": torch.zeros(k), "fusion.temp_valid": torch.zeros(1)}, None
        idx = topk_indices(det["temp_confidence"], k)
        out = {"fusion.temp_feat": det["temp_instance_feature"][idx],
               "fusion.temp_embed": det["temp_anchor_embed"][idx],
               "fusion.temp_dist": det["temp_anchor"][idx, :2].norm(dim=-1),
               "fusion.temp_valid": torch.ones(1)}
        return out, idx

    def layer(self, b: int, det: dict, mp: dict, dbg: dict) -> dict:
        """Layer b >= 1, between stage 0 and stage 1 of det and map: the `cross_gnn` selection
        (exported, before agent_cross_map changes the det features) then `agent_cross_map` + norm.

        Quirk kept (`Sparse4DHead.forward_one_layer`, op `refine`): at b = 1, `classification[-1]`
        and `prediction[-1]` are layer 0's refine outputs in the row order BEFORE the bank update,
        while `instance_feature` / `anchor_embed` are after it; the indices chosen on the former
        gather the latter (frames with memory only). Every later layer is consistent."""
        cfg = self.cfg
        a_idx = topk_indices(det["classification"][-1].sigmoid().max(dim=-1).values, cfg.plan_num_det)
        m_idx = topk_indices(mp["classification"][-1].sigmoid().max(dim=-1).values, cfg.plan_num_map)
        out = {
            "agent_feat": det["instance_feature"][a_idx],
            "agent_embed": det["anchor_embed"][a_idx],
            "agent_dist": det["prediction"][-1][a_idx, :2].norm(dim=-1),
            "map_feat": mp["instance_feature"][m_idx],
            "map_embed": mp["anchor_embed"][m_idx],
            "map_dist": polyline_distance(mp["prediction"][-1][m_idx], cfg.map_points),
        }
        dbg[f"l{b}.fusion.agent_idx"] = a_idx.float()
        dbg[f"l{b}.fusion.map_idx"] = m_idx.float()
        base = len(FUSION_OPS) * (b - 1)
        # agent_cross_map: all det queries attend to the top-`plan_num_map` map queries
        # (key = value = map feature, key_pos = map embedding, query_pos = det embedding).
        f = self.layers[base + 4](det["instance_feature"], out["map_feat"], out["map_feat"],
                                  query_pos=det["anchor_embed"], key_pos=out["map_embed"])
        det["instance_feature"] = self.layers[base + 5](f)
        dbg[f"l{b}.det.fused"] = det["instance_feature"]
        return out
