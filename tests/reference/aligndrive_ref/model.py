"""The whole perception graph: ResNet + FPN + the unified decoder (det, map, motion)."""

from __future__ import annotations

import torch
import torch.nn as nn
from safetensors.torch import load_file

from .backbone import Backbone, Fpn, stage_channels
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

    def load_weights(self, path: str, allow_unexpected: bool = False) -> None:
        """Loads a safetensors checkpoint with `load_state_dict(strict=True)`.

        BN's `num_batches_tracked` buffers (unused in eval) are filled in when absent, since the
        Rust generator does not write them. With `allow_unexpected`, tensors this graph does not
        own (e.g. the drive path's) are dropped first.
        """
        sd = load_file(path)
        own = self.state_dict()
        for k, v in own.items():
            if k.endswith("num_batches_tracked") and k not in sd:
                sd[k] = v
        if allow_unexpected:
            sd = {k: v for k, v in sd.items() if k in own}
        self.load_state_dict(sd, strict=True)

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
