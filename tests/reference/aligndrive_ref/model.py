"""The whole perception graph: ResNet + FPN + the unified decoder (det, map, motion)."""

from __future__ import annotations

import torch
import torch.nn as nn

from .backbone import Backbone, Fpn, stage_channels
from .checkpoint import load_subset
from .config import ModelCfg
from .head import OneDecoderPerception


class Head(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.onedecoder_head = OneDecoderPerception(cfg)


class Perception(nn.Module):
    """State-dict names are those of the Rust loader (`img_backbone.`, `img_neck.`, `head.onedecoder_head.`)."""

    def __init__(self, cfg: ModelCfg):
        super().__init__()
        self.cfg = cfg
        self.img_backbone = Backbone(cfg.backbone_depth)
        self.img_neck = Fpn(stage_channels(cfg.backbone_depth), cfg.embed_dims)
        self.head = Head(cfg)

    def load_weights(self, path: str, allow_unexpected: bool = False, other=None) -> dict[str, int]:
        """Strict load of the perception subset of the one (perception + planning) checkpoint.

        `other`: the planning stage's key names (allowed in the file); see
        `checkpoint.load_subset`. With `allow_unexpected`, any tensor this graph does not own is
        dropped.
        """
        return load_subset(self, path, other=other, allow_unexpected=allow_unexpected)

    @torch.no_grad()
    def features(self, images: torch.Tensor) -> list[torch.Tensor]:
        return self.img_neck(self.img_backbone(images))

    @torch.no_grad()
    def forward_frame(self, images, proj, timestamp: float, l2g):
        """One frame; returns (outputs dict, debug dict). Keeps the instance-bank state."""
        cfg = self.cfg
        feats = self.features(images)
        image_wh = torch.tensor([cfg.image_width, cfg.image_height], dtype=torch.float32)
        out, dbg = self.head.onedecoder_head(feats, proj, image_wh, timestamp, l2g)
        out["features"] = torch.cat([torch.cat([f[cam].reshape(-1) for f in feats])
                                     for cam in range(images.shape[0])])
        for lvl, f in enumerate(feats):
            dbg[f"features.l{lvl}"] = f
        return out, dbg
