"""The `[model]` keys the perception reference reads from a config TOML.

Mirrors `common/config/src/model.rs` (same key names). At `config/default.toml` the values are
those of the official inference config (`projects_sp/configs/inference/aligndrive_sota.py`,
`model.head.{det_head,map_head,fusion_model}`); the comments name the official key.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass

FPN_LEVELS = 4
# Box layout of the official code (SparseDrive's `core/box3d.py`):
# X, Y, Z, W, L, H, SIN_YAW, COS_YAW, VX, VY, VZ
BOX_DIM = 11
# `traj_layers` ends in Linear(C, 12) reshaped to 6 steps x 2 (hard-coded in the official
# SparseBox3DRefinementModule): 6 per-step displacements at 2 Hz.
TRAJ_STEPS = 6
# Fixed key points of the det DFA (`det_head.deformable_model.kps_generator.fix_scale`).
DET_FIX_SCALE = ((0.0, 0.0, 0.0), (0.45, 0.0, 0.0), (-0.45, 0.0, 0.0), (0.0, 0.45, 0.0),
                 (0.0, -0.45, 0.0), (0.0, 0.0, 0.45), (0.0, 0.0, -0.45))


@dataclass
class ModelCfg:
    backbone_depth: int
    cameras: int
    image_width: int
    image_height: int
    embed_dims: int
    num_heads: int
    num_groups: int
    ffn_dims: int                # AsymmetricFFN feedforward_channels
    decoder_layers: int          # num_decoder
    det_queries: int             # det instance_bank.num_anchor
    det_temporal: int            # det instance_bank.num_temp_instances
    det_classes: int             # det refine_layer.num_cls
    det_learnable_points: int    # det kps_generator.num_learnable_pts
    map_queries: int             # map instance_bank.num_anchor
    map_points: int              # map num_sample
    map_classes: int             # map refine_layer.num_cls
    plan_num_det: int            # fusion_model.plan_num_det
    plan_num_map: int            # fusion_model.plan_num_map
    bank_decay: float            # det instance_bank.confidence_decay
    bank_max_time_interval: float      # InstanceBank default max_time_interval
    bank_default_time_interval: float  # InstanceBank default default_time_interval
    seed: int = 20260101

    def level_hw(self, level: int) -> tuple[int, int]:
        s = 4 << level
        return self.image_height // s, self.image_width // s

    @property
    def det_points(self) -> int:
        return len(DET_FIX_SCALE) + self.det_learnable_points

    @property
    def map_kps(self) -> int:
        return self.map_points * 5 * 3  # samples x fix heights x learnable points


KEYS = [f for f in ModelCfg.__dataclass_fields__ if f != "seed"]


def load_config(path: str) -> ModelCfg:
    """Reads the flat `[model]` keys and `[weights].seed`. A missing key is an error naming it;
    keys the reference does not use (other stages' sizes) are ignored."""
    with open(path, "rb") as f:
        raw = tomllib.load(f)
    if "model" not in raw:
        raise ValueError(f"{path}: no [model] section")
    m = raw["model"]
    missing = [k for k in KEYS if k not in m]
    if missing:
        raise ValueError(f"{path}: [model] lacks {', '.join(missing)} (the reference needs every one)")
    vals = {k: m[k] for k in KEYS}
    vals["seed"] = int(raw.get("weights", {}).get("seed", 20260101))
    cfg = ModelCfg(**vals)
    if not (0 < cfg.plan_num_det <= min(cfg.det_queries, cfg.det_temporal)):
        raise ValueError(f"{path}: model.plan_num_det = {cfg.plan_num_det} must be in 1..=min(det_queries, det_temporal)")
    if not (0 < cfg.plan_num_map <= cfg.map_queries):
        raise ValueError(f"{path}: model.plan_num_map = {cfg.plan_num_map} must be in 1..=map_queries")
    return cfg
