"""The official `DeformableFeatureAggregation` (`models/blocks.py`) with the box
(`detection3d_blocks.py SparseBox3DKeyPointsGenerator`) and polyline
(`map/map_blocks.py SparsePoint3DKeyPointsGenerator`) key-point generators.

Both generators take their learnable offsets from the INSTANCE FEATURE (the DFA's `forward`
calls `kps_generator(anchor, instance_feature)`). Sampling uses
`F.grid_sample(align_corners=False, padding_mode='zeros')` and then applies the CUDA op's mask: a sample whose u or v lies outside the open interval (0, 1) contributes nothing (the
pure-PyTorch fallback of SparseDrive would keep those border samples).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .layers import lrl

GROUND_HEIGHT = -1.84023
FIX_HEIGHTS = (0.0, 0.5, -0.5, 1.0, -1.0)
MAP_LEARNABLE = 3


class BoxKeyPoints(nn.Module):
    """SparseBox3DKeyPointsGenerator: fixed points `fix_scale·exp(wlh)` + n learnable
    `(σ(learnable_fc(f)) − 0.5)·exp(wlh)`, rotated by the raw (cos, sin) of the anchor, + centre.
    `fix_scale` is a frozen Parameter of the checkpoint (loaded, never recomputed)."""

    def __init__(self, c: int, n_fixed: int, n_learnable: int):
        super().__init__()
        self.n = n_learnable
        self.fix_scale = nn.Parameter(torch.zeros(n_fixed, 3), requires_grad=False)
        self.learnable_fc = nn.Linear(c, n_learnable * 3)

    def forward(self, anchor, feature):
        size = anchor[:, None, 3:6].exp()  # [N,1,3]
        kp = self.fix_scale[None] * size
        learn = self.learnable_fc(feature).reshape(-1, self.n, 3).sigmoid() - 0.5
        kp = torch.cat([kp, learn * size], dim=1)  # [N,P,3]
        s, c = anchor[:, 6:7], anchor[:, 7:8]
        x = c * kp[..., 0] - s * kp[..., 1]
        y = s * kp[..., 0] + c * kp[..., 1]
        kp = torch.stack([x, y, kp[..., 2]], dim=-1)
        return kp + anchor[:, None, 0:3]


class PolylineKeyPoints(nn.Module):
    """SparsePoint3DKeyPointsGenerator: offsets [S,5,3,2] from the feature, 5 fixed heights."""

    def __init__(self, c: int, n_points: int):
        super().__init__()
        self.s = n_points
        self.learnable_fc = nn.Linear(c, n_points * len(FIX_HEIGHTS) * MAP_LEARNABLE * 2)

    def forward(self, anchor, feature):
        n = anchor.shape[0]
        pts = anchor.reshape(n, self.s, 2)
        off = self.learnable_fc(feature).reshape(n, self.s, len(FIX_HEIGHTS), MAP_LEARNABLE, 2)
        xy = off + pts[:, :, None, None, :]
        h = torch.tensor(FIX_HEIGHTS, dtype=anchor.dtype)[None, None, :, None].expand(xy.shape[:-1])
        z = GROUND_HEIGHT + h
        kp = torch.cat([xy, z[..., None]], dim=-1)
        return kp.reshape(n, -1, 3)


def project_points(kp, proj, image_wh):
    """kp [N,P,3], proj [Ncam,4,4] -> uv [Ncam,N,P,2] normalised by the image size."""
    ext = torch.cat([kp, torch.ones_like(kp[..., :1])], dim=-1)
    p = torch.einsum("cij,npj->cnpi", proj, ext)
    uv = p[..., :2] / torch.clamp(p[..., 2:3], min=1e-5)
    return uv / image_wh


def sample_aggregate(feats, uv, weights, groups):
    """The CUDA op: feats list of [Ncam,C,H,W]; uv [Ncam,N,P,2]; weights [N,Ncam,L,P,G] -> [N,C]."""
    ncam, n, p, _ = uv.shape
    c = feats[0].shape[1]
    valid = ((uv[..., 0] > 0) & (uv[..., 0] < 1) & (uv[..., 1] > 0) & (uv[..., 1] < 1)).to(uv.dtype)
    grid = uv * 2 - 1
    out = torch.zeros(n, groups, c // groups)
    for lvl, fm in enumerate(feats):
        s = F.grid_sample(fm, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        s = s * valid[:, None]  # [Ncam,C,N,P]
        s = s.reshape(ncam, groups, c // groups, n, p)
        w = weights[:, :, lvl]  # [N,Ncam,P,G]
        out = out + torch.einsum("cgdnp,ncpg->ngd", s, w)
    return out.reshape(n, c)


def sample_aggregate_naive(feats, uv, weights, groups):
    """Loop transcription of `deformable_aggregation_cuda.cu` (for the self-check only)."""
    ncam, n, p, _ = uv.shape
    c = feats[0].shape[1]
    gd = c // groups
    out = torch.zeros(n, c, dtype=torch.float64)
    for a in range(n):
        for pt in range(p):
            for cam in range(ncam):
                u, v = float(uv[cam, a, pt, 0]), float(uv[cam, a, pt, 1])
                if u <= 0 or u >= 1 or v <= 0 or v >= 1:
                    continue
                for lvl, fm in enumerate(feats):
                    h, w = fm.shape[2], fm.shape[3]
                    him, wim = v * h - 0.5, u * w - 0.5
                    if not (him > -1 and wim > -1 and him < h and wim < w):
                        continue
                    h0, w0 = int(torch.floor(torch.tensor(him))), int(torch.floor(torch.tensor(wim)))
                    lh, lw = him - h0, wim - w0
                    val = torch.zeros(c, dtype=torch.float64)
                    for dh, dw, cw in ((0, 0, (1 - lh) * (1 - lw)), (0, 1, (1 - lh) * lw),
                                       (1, 0, lh * (1 - lw)), (1, 1, lh * lw)):
                        y, x = h0 + dh, w0 + dw
                        if 0 <= y < h and 0 <= x < w:
                            val += cw * fm[cam, :, y, x].double()
                    for g in range(groups):
                        out[a, g * gd:(g + 1) * gd] += float(weights[a, cam, lvl, pt, g]) * val[g * gd:(g + 1) * gd]
    return out.float()


class Dfa(nn.Module):
    """Key points -> projection -> weights (camera encoder, joint softmax) -> sampling -> proj -> cat.

    `residual_mode='cat'` (det and map): returns `[output_proj(agg) ‖ f]` (2C)."""

    def __init__(self, c: int, groups: int, levels: int, kps: nn.Module, n_points: int):
        super().__init__()
        self.c, self.groups, self.levels, self.p = c, groups, levels, n_points
        self.kps_generator = kps
        self.camera_encoder = nn.Sequential(*lrl(c, 1, 2, 12))
        self.weights_fc = nn.Linear(c, groups * levels * n_points)
        self.output_proj = nn.Linear(c, c)

    def weights(self, f, emb, proj):
        ncam = proj.shape[0]
        cam = self.camera_encoder(proj[:, :3, :].reshape(ncam, 12))  # [Ncam,C]
        feat = (f + emb)[:, None] + cam[None]  # [N,Ncam,C]
        w = self.weights_fc(feat).reshape(f.shape[0], -1, self.groups).softmax(dim=-2)
        return w.reshape(f.shape[0], ncam, self.levels, self.p, self.groups)

    def forward(self, f, anchor, emb, feats, proj, image_wh, debug=None):
        kp = self.kps_generator(anchor, f)
        w = self.weights(f, emb, proj)
        uv = project_points(kp, proj, image_wh)
        agg = sample_aggregate(feats, uv, w, self.groups)
        if debug is not None:
            debug.update(kp=kp, weights=w, uv=uv, agg=agg)
        return torch.cat([self.output_proj(agg), f], dim=-1)
