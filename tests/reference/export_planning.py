"""Writes the planning parity fixtures: inputs and expected outputs for 2 consecutive frames.

    python export_planning.py --config config/tiny.toml --weights W.safetensors \
        --perception DIR --out DIR

`--weights` is the one generated checkpoint (`examples/gen_weights`: perception + planning);
the planning subset is loaded strictly, the perception tensors are allowed.
`--perception DIR` takes the perception reference's outputs of the same frames
(`DIR/expected.safetensors`, keys `f{k}.det.layer_feat`, ..., written by `export.py`) and their
inputs (`DIR/inputs.safetensors`, `f{k}.projection`), so perception -> planning is one
consistent scene; it is an error if those files are missing. Without `--perception`,
random-but-plausible perception outputs with the same names and shapes are generated (seeded;
used by `bench_planning.py`).

Outputs: `OUT/planning_inputs.safetensors`, `OUT/planning_expected.safetensors`.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np
import torch
from safetensors.torch import load_file, save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from aligndrive_ref import Perception, load_config  # noqa: E402
from aligndrive_ref.config import FPN_LEVELS  # noqa: E402
from aligndrive_ref.inputs import RIG, camera_projection  # noqa: E402
from aligndrive_ref.planning import NUM_COMMANDS, Planning, PidController, load_plan_config  # noqa: E402

FRAMES = 2
# (command index, target point (x right, y forward) m, ego speed m/s) per frame
DRIVE = [(3, (1.5, 20.0), 4.0), (0, (-3.0, 15.0), 4.3)]
PERCEPTION_KEYS = ("det.layer_feat", "det.layer_embed", "map.layer_feat", "map.layer_embed", "det.boxes",
                   "det.cls", "det.score", "motion.traj_5hz", "map.final_feat", "map.final_embed", "map.score",
                   "features")


def synthetic_perception(cfg, seed: int) -> dict[str, torch.Tensor]:
    """Random-but-plausible perception outputs (names/shapes of the perception export)."""
    g = torch.Generator().manual_seed(seed * 7919 + 3)
    c, L, na, nm, s = cfg.embed_dims, cfg.decoder_layers, cfg.det_queries, cfg.map_queries, cfg.steps
    out = {}
    proj = np.stack([camera_projection(yaw, fov, cfg.image_width, cfg.image_height)
                     for _, yaw, fov in RIG[: cfg.cameras]])
    for k in range(FRAMES):
        r = lambda *shape: torch.randn(*shape, generator=g)  # noqa: E731
        u = lambda lo, hi, *shape: lo + (hi - lo) * torch.rand(*shape, generator=g)  # noqa: E731
        out[f"f{k}.det.layer_feat"] = r(L, na, c)
        out[f"f{k}.det.layer_embed"] = r(L, na, c)
        out[f"f{k}.map.layer_feat"] = r(L, nm, c)
        out[f"f{k}.map.layer_embed"] = r(L, nm, c)
        out[f"f{k}.map.final_feat"] = r(nm, c)
        out[f"f{k}.map.final_embed"] = r(nm, c)
        out[f"f{k}.map.score"] = u(0, 1, nm)
        # agents: cars/pedestrians around the ego, constant velocity; a few close to the path
        # keep the ego's own box clear: lateral offset of at least 3 m
        side = torch.where(torch.rand(na, generator=g) < 0.5, -1.0, 1.0)
        xy = torch.stack([side * u(3, 12, na), u(-8, 35, na)], dim=-1)
        if k == 0:  # frame 0: agents ahead on the ego's lane (collisions likely)
            xy[:4, 0] = u(-2, 2, 4)
            xy[:4, 1] = u(4, 20, 4)
        size = torch.stack([u(3.8, 5.2, na), u(1.7, 2.1, na), u(1.4, 1.8, na)], dim=-1)
        ped = torch.rand(na, generator=g) < 0.2
        size[ped] = torch.tensor([0.6, 0.6, 1.7])
        yaw = u(-math.pi, math.pi, na)
        if k == 1:  # frame 1: traffic in the side lanes, driving along them
            yaw = torch.where(torch.rand(na, generator=g) < 0.5, math.pi / 2, -math.pi / 2)
        speed = u(0, 6, na)
        speed[torch.rand(na, generator=g) < 0.3] = 0.0
        vel = torch.stack([speed * torch.cos(yaw), speed * torch.sin(yaw)], dim=-1)
        boxes = torch.cat([xy, torch.full((na, 1), -1.0), size, yaw[:, None], vel, torch.zeros(na, 1)], dim=-1)
        out[f"f{k}.det.boxes"] = boxes
        t = torch.arange(s, dtype=torch.float32) * cfg.step_dt
        out[f"f{k}.motion.traj_5hz"] = xy[:, None] + vel[:, None] * t[None, :, None]
        cls = r(na, cfg.det_classes) * 2 - 2
        cls[:6, 0] += 4.0  # a few confident cars
        out[f"f{k}.det.cls"] = cls
        out[f"f{k}.det.score"] = cls.sigmoid().max(dim=-1).values * u(0.3, 1, na)
        n_feat = sum(cfg.level_hw(lvl)[0] * cfg.level_hw(lvl)[1] for lvl in range(FPN_LEVELS)) * c * cfg.cameras
        out[f"f{k}.features"] = r(n_feat)
        out[f"f{k}.projection"] = torch.tensor(proj, dtype=torch.float32)
    return out


def load_perception(cfg, path: str | None, seed: int) -> tuple[dict[str, torch.Tensor], str]:
    if path:
        exp, inp = os.path.join(path, "expected.safetensors"), os.path.join(path, "inputs.safetensors")
        if os.path.exists(exp) and os.path.exists(inp):
            e, i = load_file(exp), load_file(inp)
            out = {}
            for k in range(FRAMES):
                for name in PERCEPTION_KEYS:
                    out[f"f{k}.{name}"] = e[f"f{k}.{name}"].float()
                out[f"f{k}.projection"] = i[f"f{k}.projection"].float()
            return out, "perception reference"
        raise SystemExit(f"error: {exp} or {inp} missing (run export.py into {path} first)")
    return synthetic_perception(cfg, seed), "synthetic"


def split_features(cfg, flat: torch.Tensor) -> list[torch.Tensor]:
    """Flat features (per camera, per level [C,H,W]) -> per level [Ncam,C,H,W]."""
    c = cfg.embed_dims
    per_cam = flat.reshape(cfg.cameras, -1)
    levels, off = [], 0
    for lvl in range(FPN_LEVELS):
        h, w = cfg.level_hw(lvl)
        n = c * h * w
        levels.append(per_cam[:, off:off + n].reshape(cfg.cameras, c, h, w).contiguous())
        off += n
    return levels


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--perception", default=None)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_plan_config(args.config)
    model = Planning(cfg)
    with torch.device("meta"):
        perception_keys = list(Perception(load_config(args.config)).state_dict())
    model.load_weights(args.weights, other=perception_keys)
    model.eval()
    head = model.head.onedecoder_head
    per, source = load_perception(cfg, args.perception, cfg.seed)
    pid = PidController(cfg.pid)
    inputs, expected = {}, {}
    image_wh = torch.tensor([cfg.image_width, cfg.image_height], dtype=torch.float32)
    for k in range(FRAMES):
        cmd_i, tp, speed = DRIVE[k]
        command = torch.zeros(NUM_COMMANDS)
        command[cmd_i] = 1.0
        p = {n: per[f"f{k}.{n}"] for n in PERCEPTION_KEYS}
        p["projection"] = per[f"f{k}.projection"]
        p["features"] = split_features(cfg, per[f"f{k}.features"])
        p["image_wh"] = image_wh
        p["command"] = command
        p["target_point"] = torch.tensor(tp, dtype=torch.float32)
        for n in PERCEPTION_KEYS:
            inputs[f"f{k}.{n}"] = per[f"f{k}.{n}"]
        inputs[f"f{k}.projection"] = p["projection"]
        inputs[f"f{k}.command"] = command
        inputs[f"f{k}.target_point"] = p["target_point"]
        inputs[f"f{k}.speed"] = torch.tensor([speed], dtype=torch.float32)
        out, sel, dbg = head.forward_frame(p)
        ctrl = pid.step(sel["displacement"], sel["path"], speed)
        for n, v in out.items():
            expected[f"f{k}.{n}"] = v
        for n, v in dbg.items():
            expected[f"f{k}.dbg.{n}"] = v
        for n in ("path_index", "anchor_index", "all_collide", "stopped"):
            expected[f"f{k}.select.{n}"] = torch.tensor([int(sel[n])], dtype=torch.int64)
        for n in ("rescored", "trajectory", "displacement"):
            expected[f"f{k}.select.{n}"] = sel[n]
        expected[f"f{k}.control"] = torch.tensor([ctrl["throttle"], ctrl["brake"], ctrl["steer"],
                                                  ctrl["desired_speed"]], dtype=torch.float32)
        print(f"frame {k}: path {sel['path_index']} anchor {sel['anchor_index']} collide "
              f"{dbg['select.collide'].tolist()} stop {sel['stopped']} control {ctrl}")
    os.makedirs(args.out, exist_ok=True)
    meta = {"source": source, "config": os.path.basename(args.config)}
    save_file({k: v.contiguous().clone() for k, v in inputs.items()}, os.path.join(args.out, "planning_inputs.safetensors"),
              metadata=meta)
    save_file({k: v.contiguous().clone() for k, v in expected.items()},
              os.path.join(args.out, "planning_expected.safetensors"), metadata=meta)
    print(f"wrote {len(inputs)} inputs and {len(expected)} expected tensors ({source}) to {args.out}")


if __name__ == "__main__":
    main()
