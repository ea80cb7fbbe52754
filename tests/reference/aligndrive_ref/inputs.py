"""Deterministic synthetic inputs: a 6-camera rig in the lidar frame and smooth random images.

Lidar frame (official, Bench2Drive): x = right, y = forward, z = up, origin 1.84 m above ground.
Camera order and fields of view as the official agent (`aligndrive_b2d_agent.py CAMERAS`):
FRONT, FRONT_RIGHT, FRONT_LEFT, BACK, BACK_LEFT, BACK_RIGHT; 70 degrees, BACK 110 degrees.
Frames are 0.1 s apart (the official 10 Hz loop) and the ego drives forward and turns a little
between them, so the det bank's projection and velocity paths are exercised.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from .config import ModelCfg

MEAN = (123.675, 116.28, 103.53)
STD = (58.395, 57.12, 57.375)
# (name, yaw about z in degrees (positive = to the left), horizontal FOV in degrees)
RIG = [("FRONT", 0.0, 70.0), ("FRONT_RIGHT", -55.0, 70.0), ("FRONT_LEFT", 55.0, 70.0),
       ("BACK", 180.0, 110.0), ("BACK_LEFT", 110.0, 70.0), ("BACK_RIGHT", -110.0, 70.0)]
FRAME_DT = 0.1      # s, the official 10 Hz
EGO_SPEED = 8.0     # m/s forward
EGO_YAW_RATE = 0.2  # rad/s
CAMERA_Z = 1.6 - 1.84  # 1.6 m above the ground, which lies at z = -1.84 in the lidar frame


def camera_projection(yaw_deg: float, hfov_deg: float, w: int, h: int) -> np.ndarray:
    """4x4 lidar -> image matrix K·[R|t] (OpenCV camera axes: x right, y down, z forward)."""
    th = math.radians(yaw_deg)
    fwd = np.array([-math.sin(th), math.cos(th), 0.0])
    right = np.array([math.cos(th), math.sin(th), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    r = np.stack([right, down, fwd])
    centre = np.array([0.0, 0.0, CAMERA_Z]) + 0.5 * fwd  # cameras sit 0.5 m out from the roof centre
    t = -r @ centre
    f = (w / 2) / math.tan(math.radians(hfov_deg) / 2)
    k = np.array([[f, 0, w / 2, 0], [0, f, h / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)
    rt = np.eye(4)
    rt[:3, :3], rt[:3, 3] = r, t
    return k @ rt


def pose(x: float, y: float, yaw: float) -> np.ndarray:
    """lidar2global for a lidar at (x, y) with heading `yaw` (rotation about z)."""
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = [x, y, 1.84]
    return m


def make_images(cfg: ModelCfg, frame: int, seed: int) -> torch.Tensor:
    """Smooth random RGB images in [0, 255], normalised with the ImageNet mean/std."""
    g = torch.Generator().manual_seed(seed * 1000 + 17)
    ncam, h, w = cfg.cameras, cfg.image_height, cfg.image_width
    coarse = torch.rand(ncam, 3, max(h // 16, 2), max(w // 16, 2), generator=g) * 255
    img = F.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=False)
    img = torch.roll(img, shifts=3 * frame, dims=3)  # the scene moves a little between frames
    fine = torch.rand(ncam, 3, h, w, generator=torch.Generator().manual_seed(seed * 1000 + 31 + frame)) * 40 - 20
    img = (img + fine).clamp(0, 255)
    mean = torch.tensor(MEAN)[None, :, None, None]
    std = torch.tensor(STD)[None, :, None, None]
    return ((img - mean) / std).float().contiguous()


def make_inputs(cfg: ModelCfg, frames: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    """`f{k}.images [Ncam,3,H,W]`, `f{k}.projection [Ncam,4,4]`, `f{k}.lidar2global [4,4]`, `f{k}.timestamp [1] f64`."""
    out = {}
    proj = np.stack([camera_projection(yaw, fov, cfg.image_width, cfg.image_height)
                     for _, yaw, fov in RIG[: cfg.cameras]])
    yaw0 = 0.3
    x, y = 120.0, 40.0
    for k in range(frames):
        yaw = yaw0 + EGO_YAW_RATE * FRAME_DT * k
        l2g = pose(x, y, yaw)
        step = EGO_SPEED * FRAME_DT
        x, y = x - step * math.sin(yaw), y + step * math.cos(yaw)  # lidar +y in the global frame
        out[f"f{k}.images"] = make_images(cfg, k, seed)
        out[f"f{k}.projection"] = torch.tensor(proj, dtype=torch.float32)
        out[f"f{k}.lidar2global"] = torch.tensor(l2g, dtype=torch.float32)
        out[f"f{k}.timestamp"] = torch.tensor([12.3 + FRAME_DT * k], dtype=torch.float64)
    return out
