"""The perception graph: ResNet + FPN and the perception half of the official `UnifiedHead`.

`UnifiedHead.forward` (`models/unified_head.py`), per layer i = 0..L-1:
  det stage 0 -> map stage 0 -> [plan stage 0] -> (i >= 1) fusion layer i
  -> det stage 1 -> map stage 1 -> [plan stage 1]
The plan ops (in brackets) and the plan ops of the fusion layer run in the drive-path process
from the `fusion.*` tensors exported here; they never write det or map state, so perception
runs alone. After the layers: the det bank caches the final instances (the map bank has none).
"""

from __future__ import annotations

import time

import torch
import torch.nn as nn

from .backbone import Backbone, Fpn, stage_channels
from .checkpoint import load_subset
from .config import ModelCfg
from .fusion import PerceptionFusion
from .heads import SparseHead

FUSION_KEYS = ("agent_feat", "agent_embed", "agent_dist", "map_feat", "map_embed", "map_dist")


class Head(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.det_head = SparseHead(cfg, "det")
        self.map_head = SparseHead(cfg, "map")
        self.fusion_model = PerceptionFusion(cfg)


def decode_boxes(a: torch.Tensor) -> torch.Tensor:
    """`detection3d/decoder.py decode_box`: x, y, z, exp(w, l, h), atan2(sin, cos), vx, vy, vz."""
    return torch.cat([a[:, 0:3], a[:, 3:6].exp(), torch.atan2(a[:, 6:7], a[:, 7:8]), a[:, 8:11]], dim=-1)


class Perception(nn.Module):
    """State-dict names are the official checkpoint's (`img_backbone.`, `img_neck.`,
    `head.det_head.`, `head.map_head.`, `head.fusion_model.layers.{6(b-1)+4,+5}.`)."""

    def __init__(self, cfg: ModelCfg):
        super().__init__()
        self.cfg = cfg
        self.img_backbone = Backbone(cfg.backbone_depth)
        self.img_neck = Fpn(stage_channels(cfg.backbone_depth), cfg.embed_dims)
        self.head = Head(cfg)
        # wall time per decoder layer (det+map stages and the fusion layer), for bench_perception.py
        self.layer_times: list[float] = []

    def load_weights(self, path: str) -> dict[str, int]:
        """Strict load of the perception subset of the one checkpoint (see checkpoint.py)."""
        return load_subset(self, path)

    @torch.no_grad()
    def features(self, images: torch.Tensor) -> list[torch.Tensor]:
        return self.img_neck(self.img_backbone(images))

    @torch.no_grad()
    def head_frame(self, feats, proj, timestamp: float, l2g):
        """The head on given FPN features: (outputs, debug). Keeps the det bank's state."""
        cfg = self.cfg
        h = self.head
        image_wh = torch.tensor([cfg.image_width, cfg.image_height], dtype=torch.float32)
        det = h.det_head.begin(timestamp, l2g)
        mp = h.map_head.begin(timestamp, l2g)
        out, dbg = {}, {}
        temp, temp_idx = h.fusion_model.temporal(det)
        out.update(temp)
        if temp_idx is not None:
            dbg["temp_idx"] = temp_idx.float()
            dbg["bank.temp_anchor"] = det["temp_anchor"]
            dbg["bank.temp_conf"] = det["temp_confidence"]
        dbg["bank.dt"] = det["time_interval"].reshape(1)
        fused = {k: [] for k in FUSION_KEYS}
        self.layer_times = []
        for i in range(cfg.decoder_layers):
            t0 = time.perf_counter()
            h.det_head.run(i, 0, det, feats, proj, image_wh, dbg)
            h.map_head.run(i, 0, mp, feats, proj, image_wh, dbg)
            if i >= 1:
                for k, v in h.fusion_model.layer(i, det, mp, dbg).items():
                    fused[k].append(v)
            h.det_head.run(i, 1, det, feats, proj, image_wh, dbg)
            h.map_head.run(i, 1, mp, feats, proj, image_wh, dbg)
            self.layer_times.append(time.perf_counter() - t0)
        for k, v in fused.items():
            out[f"fusion.{k}"] = torch.stack(v)
        cls, q, a = det["classification"][-1], det["quality"][-1], det["anchor"]
        out.update({
            "det.anchor": a, "det.cls": cls, "det.quality": q, "det.traj": det["traj"][-1],
            "det.final_feat": det["instance_feature"], "det.final_embed": det["anchor_embed"],
            "det.boxes": decode_boxes(a),
            # max σ(cls) per query (CONTRACT.md; the confidence every official consumer uses:
            # QueryFusion / DrivePathPredictor top-k). The official SparseBox3DDecoder's
            # `scores_3d` also multiplies σ(quality[:, CNS]); det.quality carries it.
            "det.score": cls.sigmoid().max(dim=-1).values,
            "map.anchor": mp["anchor"], "map.cls": mp["classification"][-1],
            "map.final_feat": mp["instance_feature"], "map.final_embed": mp["anchor_embed"],
            "map.score": mp["classification"][-1].sigmoid().max(dim=-1).values,
        })
        h.det_head.end(det, timestamp, l2g)
        h.map_head.end(mp, timestamp, l2g)
        return out, dbg

    @torch.no_grad()
    def forward_frame(self, images, proj, timestamp: float, l2g):
        """One frame; returns (outputs dict, debug dict)."""
        feats = self.features(images)
        out, dbg = self.head_frame(feats, proj, timestamp, l2g)
        out["features"] = torch.cat([torch.cat([f[cam].reshape(-1) for f in feats])
                                     for cam in range(images.shape[0])])
        return out, dbg
