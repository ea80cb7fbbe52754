"""The `[model]` (and the few `[planning]`) keys the perception reference needs, read from TOML.

Mirrors `common/config/src/model.rs` (same names, same defaults).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field

FPN_LEVELS = 4


@dataclass
class ModelCfg:
    backbone_depth: int
    cameras: int
    image_width: int
    image_height: int
    embed_dims: int
    num_heads: int
    num_groups: int
    decoder_layers: int
    det_queries: int
    det_temporal: int
    det_classes: int
    map_queries: int
    map_temporal: int
    map_points: int
    map_classes: int
    motion_modes: int
    motion_steps: int
    det_static_classes: list = field(default_factory=list)
    det_learnable_points: int = 6
    motion_interval: float = 0.5
    bank_decay: float = 0.6
    bank_max_time_interval: float = 2.0
    bank_default_time_interval: float = 0.5
    # From [planning]: the 5 Hz agent trajectory has horizon+1 steps of step_dt seconds.
    traj_steps: int = 16
    traj_dt: float = 0.2
    seed: int = 20260101

    def level_hw(self, level: int) -> tuple[int, int]:
        s = 4 << level
        return self.image_height // s, self.image_width // s

    @property
    def det_points(self) -> int:
        return 7 + self.det_learnable_points

    @property
    def map_kps(self) -> int:
        return self.map_points * 15


def load_config(path: str) -> ModelCfg:
    with open(path, "rb") as f:
        raw = tomllib.load(f)
    m = dict(raw["model"])
    plan = raw.get("planning", {})
    m["traj_steps"] = int(plan.get("horizon", 15)) + 1
    m["traj_dt"] = float(plan.get("step_dt", 0.2))
    m["seed"] = int(raw.get("weights", {}).get("seed", 20260101))
    return ModelCfg(**m)
