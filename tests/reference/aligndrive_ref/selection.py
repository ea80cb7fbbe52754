"""Torch reference of the official rule-based selection (`fast` collision mode).

Our own formulation of the semantics documented in `docs/selection-and-control.md` (official
sources: `longitudinal_planning_module.py` `obtain_scored_waypoints` / `select_final_waypoints`,
`score_module/compute_b2d_score_wyh.py` `score_prediction`); every tensor is float32 and one
frame is processed at a time. Shapes: candidates [M, C, T, 2] per-step, scores [M, C],
drive paths [M, P, 2] per-step, agent corners [A, T+1, 4, 2], confidence / class [A].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

F32 = torch.float32


@dataclass
class SelectionCfg:
    rule_threshold: float = 0.6
    light_boost: float = 3.0
    light_boost_candidates: int = 2
    not_turning_waypoint: int = 2
    not_turning_lateral: float = 1.0
    agent_min_confidence: float = 0.3
    ignored_classes: tuple = (4, 5, 6, 7, 8, 10, 11)
    ego_half_length: float = 2.042
    ego_half_width: float = 0.925
    ego_start_heading: float = 1.57
    heading_hold_distance: float = 0.1
    hard_gap: float = 0.3
    soft_gap: float = 0.05
    max_accel: float = 3.75
    max_brake: float = 9.0
    step_dt: float = 0.2
    close_loop: bool = True


# ---------------------------------------------------------------- geometry

def box_corners(steps: torch.Tensor, x0, y0, yaw0, half_length, half_width, hold) -> torch.Tensor:
    """[..., T, 2] per-step displacements -> [..., T, 4, 2] rectangle corners.

    Heading per step from the step direction, kept from the previous step (from `yaw0` before
    the first) when the step is shorter than `hold`; unwrapped by summing wrapped differences.
    """
    length = torch.linalg.vector_norm(steps, dim=-1)
    raw = torch.atan2(steps[..., 1], steps[..., 0])
    heads = []
    prev = torch.as_tensor(yaw0, dtype=F32).expand(steps.shape[:-2]).clone()
    for t in range(steps.shape[-2]):
        cur = torch.where(length[..., t] < hold, prev, raw[..., t])
        heads.append(cur)
        prev = cur
    heads = torch.stack(heads, dim=-1)
    two_pi = 2 * math.pi
    diff = heads[..., 1:] - heads[..., :-1] + math.pi
    diff = diff - two_pi * torch.floor(diff / two_pi) - math.pi
    yaw = torch.cat([heads[..., :1], heads[..., :1] + torch.cumsum(diff, dim=-1)], dim=-1)
    centre_x = torch.cumsum(steps[..., 0], dim=-1) + x0
    centre_y = torch.cumsum(steps[..., 1], dim=-1) + y0
    lx = torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=F32) * half_length
    ly = torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=F32) * half_width
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
    gx = c * lx - s * ly + centre_x[..., None]
    gy = s * lx + c * ly + centre_y[..., None]
    return torch.stack([gx, gy], dim=-1)


def _segment_distance(p, a, b):
    ab = b - a
    den = (ab * ab).sum(-1)
    t = torch.where(den > 1e-12, ((p - a) * ab).sum(-1) / den.clamp_min(1e-12), torch.zeros_like(den))
    t = t.clamp(0.0, 1.0)
    return torch.linalg.vector_norm(p - (a + t[..., None] * ab), dim=-1)


def rect_signed_distance(r1: torch.Tensor, r2: torch.Tensor):
    """[..., 4, 2] x [..., 4, 2] -> (overlap [...] bool, signed distance [...]).

    Overlap: every gap of the two rectangles' projections on the four edge directions is
    negative; then the distance is the largest (negative) gap. Otherwise the exact boundary
    distance, the minimum over vertex-to-edge distances in both directions.
    """
    r1, r2 = torch.broadcast_tensors(r1, r2)
    dirs = torch.stack([r1[..., 0, :] - r1[..., 1, :], r1[..., 1, :] - r1[..., 2, :],
                        r2[..., 0, :] - r2[..., 1, :], r2[..., 1, :] - r2[..., 2, :]], dim=-2)
    dirs = dirs / torch.linalg.vector_norm(dirs, dim=-1, keepdim=True)
    p1 = (dirs[..., :, None, :] * r1[..., None, :, :]).sum(-1)   # [..., 4 axes, 4 corners]
    p2 = (dirs[..., :, None, :] * r2[..., None, :, :]).sum(-1)
    gaps = torch.cat([p1.amin(-1) - p2.amax(-1), p2.amin(-1) - p1.amax(-1)], dim=-1)
    overlap = (gaps < 0).all(-1)
    nxt = [1, 2, 3, 0]
    d12 = _segment_distance(r1[..., :, None, :], r2[..., None, :, :], r2[..., None, nxt, :])
    d21 = _segment_distance(r2[..., :, None, :], r1[..., None, :, :], r1[..., None, nxt, :])
    apart = torch.minimum(d12.flatten(-2).amin(-1), d21.flatten(-2).amin(-1))
    return overlap, torch.where(overlap, gaps.amax(-1), apart)


def speed_limited(steps: torch.Tensor, v0: float, cfg: SelectionCfg) -> torch.Tensor:
    """[C, T, 2] per-step (zero step first) -> rescaled so the step speed changes by at most
    +max_accel*dt / -max_brake*dt per step, starting from v0."""
    dt = cfg.step_dt
    ideal = torch.linalg.vector_norm(steps, dim=-1) / dt
    up = torch.tensor(cfg.max_accel * dt, dtype=F32)
    down = torch.tensor(-cfg.max_brake * dt, dtype=F32)
    v = [torch.full_like(ideal[:, 0], v0)]
    for t in range(1, steps.shape[1]):
        v.append(v[-1] + torch.clamp(ideal[:, t] - v[-1], down, up))
    v = torch.stack(v, dim=1)
    scale = torch.where(ideal > 1e-4, v / torch.where(ideal > 1e-4, ideal, torch.ones_like(ideal)),
                        torch.ones_like(ideal))
    return steps * scale[..., None]


def time_score(first: torch.Tensor, steps: int) -> torch.Tensor:
    """First colliding step (index, `steps` = none) -> rounded time score."""
    half = steps // 2
    late = (first.to(F32) - torch.tensor(half - 0.1, dtype=F32)) / half
    s = torch.where(first < half, torch.zeros_like(late), late)
    s = torch.where(first >= steps, torch.ones_like(s), s)
    return torch.round(s * 100) / 100


def place_on_path(steps: torch.Tensor, path: torch.Tensor) -> torch.Tensor:
    """[T, 2] per-step waypoints, [P, 2] per-step path -> [T+1, 2] points on the path at the
    waypoints' cumulative step lengths (linear extrapolation past the last segment)."""
    zero = torch.zeros(1, dtype=F32)
    q = torch.cat([zero, torch.cumsum(torch.linalg.vector_norm(steps, dim=-1), 0)])
    s = torch.cat([zero, torch.cumsum(torch.linalg.vector_norm(path, dim=-1), 0)])
    pts = torch.cat([torch.zeros(1, 2, dtype=F32), torch.cumsum(path, 0)])
    seg = torch.searchsorted(s, q, right=True).clamp(1, s.numel() - 1)
    s0, s1 = s[seg - 1], s[seg]
    frac = ((q - s0) / (s1 - s0 + 1e-8))[:, None]
    return pts[seg - 1] + frac * (pts[seg] - pts[seg - 1])


# ---------------------------------------------------------------- selection

def _desc_stable(v: torch.Tensor) -> list:
    return torch.argsort(v, descending=True, stable=True).tolist()


def _choose(reference, rule, thr, stuck, current):
    rule_l = rule.tolist()
    fastest = next((j for j in reversed(range(len(rule_l))) if rule_l[j] > thr), -1)
    for j in _desc_stable(reference):
        if rule_l[j] >= thr:
            return j, 0, fastest
    best = _desc_stable(rule)[0]
    if rule_l[best] > 0:
        return best, 1, fastest
    if stuck and current:
        return _desc_stable(reference)[0], 2, fastest
    return 0, 3, fastest


def select(inp: dict, cfg: SelectionCfg, is_stuck: bool) -> dict:
    """One frame. `inp`: mode_logits [M], candidates [M,C,T,2], scores [M,C], drive_paths
    [M,P,2], agent_corners [A,T+1,4,2], agent_confidence [A], agent_class [A], light_state,
    ego_speed. Returns the named outputs (float32 tensors)."""
    cands_all = inp["candidates"]
    _, n_c, n_t, _ = cands_all.shape
    mode = int(torch.argmax(inp["mode_logits"]))
    cands = cands_all[mode]
    path = inp["drive_paths"][mode]
    ref = inp["scores"][mode].clone()
    ref_best = int(torch.argmax(ref))
    light = int(inp["light_state"])
    lateral = torch.cumsum(path[:, 0], 0)[cfg.not_turning_waypoint]
    boost = light == 1 and not is_stuck and bool(lateral.abs() < cfg.not_turning_lateral)
    if boost:
        ref[: cfg.light_boost_candidates] += cfg.light_boost

    cls = inp["agent_class"].round().long()
    keep = inp["agent_confidence"] >= cfg.agent_min_confidence
    for c in cfg.ignored_classes:
        keep &= cls != c
    corners = inp["agent_corners"]                              # [A, T+1, 4, 2]
    extent = (corners.amax(-2) - corners.amin(-2)).abs().sum(-1)  # [A, T+1]
    valid = keep[:, None] & (extent > 0)

    steps = torch.cat([torch.zeros(n_c, 1, 2, dtype=F32), cands], dim=1)
    limited = speed_limited(steps, float(inp["ego_speed"]), cfg)
    ego = box_corners(limited, 0.0, 0.0, cfg.ego_start_heading, cfg.ego_half_length,
                      cfg.ego_half_width, cfg.heading_hold_distance)  # [C, T+1, 4, 2]
    ov, dist = rect_signed_distance(ego[:, None], corners[None])     # [C, A, T+1]
    ov = ov & valid[None]
    gap = torch.where(valid[None], dist.clamp_min(0.0), torch.full_like(dist, 100.0))
    overlap = ov.any(1)                                              # [C, T+1]
    min_gap = gap.amin(1)
    current = bool(overlap[:, 0].any())

    def first_hit(thr):
        hit = overlap[:, 1:] | (min_gap[:, 1:] < thr)
        idx = torch.arange(n_t).expand(n_c, n_t)
        return torch.where(hit, idx, torch.full_like(idx, n_t)).amin(1)

    first_hard, first_soft = first_hit(cfg.hard_gap), first_hit(cfg.soft_gap)
    rule_hard, rule_soft = time_score(first_hard, n_t), time_score(first_soft, n_t)

    used, used_first = (rule_soft, first_soft) if is_stuck else (rule_hard, first_hard)
    winner, fallback, fastest = _choose(ref, used, cfg.rule_threshold, is_stuck, current)
    retry = fallback != 0
    if retry:
        winner, fallback, fastest = _choose(ref, rule_soft, cfg.rule_threshold, is_stuck, current)
        used, used_first = rule_soft, first_soft

    chosen = cands[winner]
    if cfg.close_loop:
        placed = place_on_path(chosen, path)
        waypoints = torch.cumsum(placed[1:] - placed[:-1], 0)
    else:
        waypoints = torch.cumsum(chosen, 0)
    fastest_wp = torch.cumsum(cands[fastest], 0) if fastest >= 0 else torch.zeros(n_t, 2, dtype=F32)

    f = lambda x: torch.tensor([float(x)], dtype=F32)  # noqa: E731
    return {
        "mode": f(mode), "candidate": f(winner), "reference_candidate": f(ref_best),
        "waypoints": waypoints, "fastest_threshold": f(fastest), "fastest_waypoints": fastest_wp,
        "reference_scores": ref, "rule_hard": rule_hard, "rule_soft": rule_soft, "rule_used": used,
        "first_collision_hard": first_hard.to(F32), "first_collision_soft": first_soft.to(F32),
        "collides": (used_first < n_t).to(F32), "overlap": overlap.to(F32), "min_gap": min_gap,
        "current_collision": f(current), "red_light_boost": f(boost), "soft_retry": f(retry),
        "fallback": f(fallback), "is_stuck": f(is_stuck),
    }
