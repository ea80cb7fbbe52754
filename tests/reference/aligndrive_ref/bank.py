"""The official `InstanceBank` (`models/instance_bank.py`) of the det and map heads, batch 1,
`queue_length=1` (no multi-frame queue at the SOTA config).

det: `num_temp_instances` cached instances (600), decay 0.6, its OWN time interval; the cached
anchors are projected with `SparseBox3DKeyPointsGenerator.anchor_projection` (centre moved by
v·dt then transformed, yaw and velocity rotated). No velocity zeroing of any class.
map: `num_temp_instances=0`: `cache` returns at once, so `get` never has memory (interval 0.5).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import BOX_DIM, ModelCfg
from .layers import topk_indices


def project_boxes(anchor, t, dt):
    """`anchor_projection(anchor, [T_prev2cur], time_intervals=[-dt])`: c' = R(c + v·dt) + t,
    (cos, sin)' = R2 (cos, sin) stored back as (sin', cos'), v' = R v."""
    r, tr = t[:3, :3], t[:3, 3]
    c = anchor[:, 0:3] + anchor[:, 8:11] * dt
    c = c @ r.T + tr
    cs = anchor[:, [7, 6]] @ t[:2, :2].T
    v = anchor[:, 8:11] @ r.T
    return torch.cat([c, anchor[:, 3:6], cs[:, 1:2], cs[:, 0:1], v], dim=-1)


class AnchorHandler(nn.Module):
    """`instance_bank.anchor_handler` = a default `SparseBox3DKeyPointsGenerator()`: only its
    `fix_scale [1,3]` is in the checkpoint (the projection is a static method)."""

    def __init__(self):
        super().__init__()
        self.fix_scale = nn.Parameter(torch.zeros(1, 3), requires_grad=False)


class DetBank(nn.Module):
    def __init__(self, cfg: ModelCfg):
        super().__init__()
        self.cfg = cfg
        self.n, self.n_temp = cfg.det_queries, cfg.det_temporal
        self.anchor = nn.Parameter(torch.zeros(self.n, BOX_DIM))
        self.instance_feature = nn.Parameter(torch.zeros(self.n, cfg.embed_dims), requires_grad=False)
        self.anchor_handler = AnchorHandler()
        self.reset()

    def reset(self):
        self.cached_feature = self.cached_anchor = self.confidence = None
        self.timestamp = self.lidar2global = None
        self.mask = True

    def get(self, timestamp: float, l2g: torch.Tensor) -> dict:
        """`InstanceBank.get`: returns the head's initial feature dict."""
        cfg = self.cfg
        s = {"instance_feature": self.instance_feature.detach().clone(),
             "anchor": self.anchor.detach().clone()}
        if self.cached_anchor is not None:
            # time_interval = (t - t_prev) in the metas' dtype, then `.to(float32)`
            dt = float(torch.tensor(timestamp - self.timestamp, dtype=torch.float64).float())
            self.mask = abs(dt) <= cfg.bank_max_time_interval
            # T_temp2cur = T_global_inv(cur) @ T_global(prev), made in float64, used as float32
            t = (torch.linalg.inv(l2g.double()) @ self.lidar2global.double()).float()
            self.cached_anchor = project_boxes(self.cached_anchor, t, torch.tensor(dt, dtype=torch.float32))
            dt_out = dt if (dt != 0 and self.mask) else cfg.bank_default_time_interval
        else:
            self.reset()
            dt_out = cfg.bank_default_time_interval
        s.update(temp_instance_feature=self.cached_feature, temp_anchor=self.cached_anchor,
                 temp_confidence=self.confidence,
                 time_interval=torch.tensor(dt_out, dtype=torch.float32))
        return s

    def update(self, feat, anchor, cls):
        """`InstanceBank.update` after the first refine: [cached ‖ top-(N−N_temp) current by max
        logit]; when the gap exceeded `max_time_interval`, the current rows stay and the cached
        confidences are zeroed."""
        if self.cached_feature is None:
            return feat, anchor
        idx = topk_indices(cls.max(dim=-1).values, self.n - self.n_temp)
        if not self.mask:
            self.confidence = torch.zeros_like(self.confidence)
            return feat, anchor
        return (torch.cat([self.cached_feature, feat[idx]], dim=0),
                torch.cat([self.cached_anchor, anchor[idx]], dim=0))

    def cache(self, feat, anchor, cls, timestamp, l2g):
        """`InstanceBank.cache`: c = σ(max logit); c[:N_temp] = max(decay·c_prev, c[:N_temp]);
        keep the top N_temp (feature, anchor, confidence)."""
        if self.n_temp <= 0:
            return
        conf = cls.max(dim=-1).values.sigmoid()
        if self.confidence is not None:
            conf = conf.clone()
            conf[: self.n_temp] = torch.maximum(self.confidence * self.cfg.bank_decay, conf[: self.n_temp])
        if self.n_temp == conf.shape[0]:
            idx = torch.arange(self.n_temp)
        else:
            idx = topk_indices(conf, self.n_temp)
        self.confidence = conf[idx]
        self.cached_feature = feat[idx].clone()
        self.cached_anchor = anchor[idx].clone()
        self.timestamp = timestamp
        self.lidar2global = l2g.clone()


class MapBank(nn.Module):
    """Map `InstanceBank` with `num_temp_instances=0`: parameters only, never any memory."""

    def __init__(self, cfg: ModelCfg):
        super().__init__()
        self.cfg = cfg
        self.anchor = nn.Parameter(torch.zeros(cfg.map_queries, 2 * cfg.map_points))
        self.instance_feature = nn.Parameter(torch.zeros(cfg.map_queries, cfg.embed_dims))

    def get(self, timestamp: float, l2g: torch.Tensor) -> dict:
        return {"instance_feature": self.instance_feature.detach().clone(),
                "anchor": self.anchor.detach().clone(), "temp_instance_feature": None,
                "temp_anchor": None, "temp_confidence": None,
                "time_interval": torch.tensor(self.cfg.bank_default_time_interval, dtype=torch.float32)}

    def update(self, feat, anchor, cls):
        return feat, anchor

    def cache(self, feat, anchor, cls, timestamp, l2g):
        return
