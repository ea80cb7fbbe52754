"""Writes the longitudinal-head parity fixtures: seeded synthetic inputs and every output and
per-layer tensor of the torch reference, for 2 frames.

    python export_longitudinal.py --config config/tiny.toml --weights W.safetensors --out DIR

`--weights`: `cargo run --release -p aligndrive-model --example gen_weights` (the whole graph)
(`head.longitudinal_head.*`, loaded strictly; other tensors are ignored).
Outputs: `DIR/longitudinal_inputs.safetensors` (`f{k}.<input>`),
`DIR/longitudinal_expected.safetensors` (`f{k}.long.<output>`, `f{k}.dbg.<intermediate>`, and
`f{k}.fixed.long.<output>`: the same frame with `anchor_segments = path_projection = "fixed"`).
`--perception PDIR --drive-path DDIR` (the chained graph, `parity.sh`): the head's inputs are the
torch perception export's (`det.*`, `map.*`) and the drive-path export's (`path.step`,
`path.mode_feat`) of the same frames instead of the synthetic scene; same keys written.

The scene: six curving drive paths; confident agents on and beside the paths (a slow car
ahead on the straight mode, a crossing car, a parked car beside a curve), low-confidence ones
(zeroed), traffic lights (frame 0: `traffic_light_0` ahead within 15°, 1..40 m -> state 1;
frame 1: the nearest-bearing light is out of range -> state 0), random map instances.
Confidences are distinct (no top-k ties).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tomllib

import numpy as np
import torch
from safetensors.torch import load_file, save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from aligndrive_ref.longitudinal import LongitudinalHead  # noqa: E402

FRAMES = 2


def logit(p):
    return math.log(p / (1 - p))


def scene(cfg: dict, model: dict, frame: int, g: torch.Generator) -> dict[str, torch.Tensor]:
    e, na, nm = model["embed_dims"], model["det_queries"], model["map_queries"]
    p, cm, td = model["map_points"], model["map_classes"], 6  # det.traj: the official 6 steps at 2 Hz (fixed)
    m, t, classes = cfg["modes"], cfg["path_points"], cfg["agent_classes"]
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    u = lambda lo, hi, *s: lo + (hi - lo) * torch.rand(*s, generator=g)  # noqa: E731

    # drive paths: 2 m steps from heading +y (x right, y forward), one curvature per mode
    curv = torch.tensor([-0.10, -0.05, 0.0, 0.03, 0.07, 0.12]) * (1.0 + 0.2 * frame)
    paths = []
    for i in range(m):
        theta = torch.cumsum(torch.full((t,), float(curv[i % 6])) + 0.01 * r(t), 0)
        length = 2.0 + 0.05 * r(t)
        paths.append(torch.stack([length * torch.sin(theta), length * torch.cos(theta)], -1))
    paths = torch.stack(paths).reshape(m, 2 * t)

    # detections: background clutter with low confidence, then the scene's agents
    anchor = torch.zeros(na, 11)
    anchor[:, 0] = u(-30, 30, na)
    anchor[:, 1] = u(-20, 40, na)
    anchor[:, 2] = -1.0
    anchor[:, 3] = torch.log(u(3.8, 5.0, na))
    anchor[:, 4] = torch.log(u(1.7, 2.1, na))
    anchor[:, 5] = torch.log(u(1.4, 1.8, na))
    yaw = u(-math.pi, math.pi, na)
    anchor[:, 6], anchor[:, 7] = torch.sin(yaw), torch.cos(yaw)
    cls = r(na, classes)
    traj = 0.3 * r(na, td, 2)
    conf = torch.linspace(0.05, 0.28, na)[torch.randperm(na, generator=g)]  # all below 0.3
    cls_id = torch.randint(0, classes, (na,), generator=g)

    def put(i, x, y, heading, size, cls_k, p_conf, step):
        anchor[i, :2] = torch.tensor([x, y])
        anchor[i, 3:6] = torch.log(torch.tensor(size))
        anchor[i, 6], anchor[i, 7] = math.sin(heading), math.cos(heading)
        cls_id[i] = cls_k
        conf[i] = p_conf
        traj[i] = torch.tensor(step)[None].repeat(td, 1) + 0.05 * r(td, 2)

    fwd = math.pi / 2  # +y in the box yaw convention atan2(sin, cos)
    # slow car ahead on the straight mode (collides with the fast candidates only)
    put(0, 0.2, 14.0 - 3.0 * frame, fwd, [4.5, 1.9, 1.6], 0, 0.93, [0.0, 0.6])
    # crossing car from the right
    put(1, 9.0, 9.0, math.pi, [4.2, 1.8, 1.5], 0, 0.87, [-2.5, 0.0])
    # parked van beside the left curve
    put(2, -6.0, 12.0, fwd, [5.0, 2.0, 2.0], 1, 0.81, [0.0, 0.0])
    # pedestrian near the right paths
    put(3, 4.0, 6.0, 0.0, [0.6, 0.6, 1.7], 9, 0.76, [0.4, 0.0])
    # a moving truck behind
    put(4, -1.0, -9.0, fwd, [8.0, 2.5, 3.0], 2, 0.70, [0.0, 3.0])
    # lights: frame 0 state 1 (ahead, 20 m, 3 deg); frame 1 nearest bearing is 50 m away
    if frame == 0:
        put(5, 1.0, 20.0, fwd, [0.5, 0.5, 1.0], 6, 0.66, [0.0, 0.0])
        put(6, -8.0, 15.0, fwd, [0.5, 0.5, 1.0], 8, 0.61, [0.0, 0.0])
    else:
        put(5, 0.5, 50.0, fwd, [0.5, 0.5, 1.0], 7, 0.66, [0.0, 0.0])
        put(6, 10.0, 15.0, fwd, [0.5, 0.5, 1.0], 8, 0.61, [0.0, 0.0])
    # a confident-looking but sub-threshold agent on the path (zeroed, kept in attention)
    put(7, 0.0, 5.0, fwd, [4.5, 1.9, 1.6], 0, 0.29, [0.0, 1.0])
    idx = torch.arange(na)
    chosen = torch.tensor([logit(float(c)) for c in conf])
    cls = chosen[:, None] - 0.5 - cls.abs()  # every other class strictly below the chosen one
    cls[idx, cls_id] = chosen

    # map: polylines around, random features
    base = torch.stack([u(-15, 15, nm), u(-5, 30, nm)], -1)
    direction = u(-math.pi, math.pi, nm)
    along = torch.linspace(-8, 8, p)
    pts = base[:, None] + along[None, :, None] * torch.stack([torch.cos(direction), torch.sin(direction)], -1)[:, None]
    map_cls = r(nm, cm) + torch.linspace(-2, 2, nm)[:, None]
    return {
        "det_anchor": anchor,
        "det_cls": cls,
        "det_traj": traj,
        "map_anchor": pts.reshape(nm, 2 * p),
        "map_cls": map_cls,
        "map_feat": r(nm, e),
        "map_embed": r(nm, e),
        "drive_paths": paths,
        "mode_feature": r(m, e),
    }


INPUT_NAMES = {
    "det_anchor": "det.anchor",
    "det_cls": "det.cls",
    "det_traj": "det.traj",
    "map_anchor": "map.anchor",
    "map_cls": "map.cls",
    "map_feat": "map.final_feat",
    "map_embed": "map.final_embed",
    "drive_paths": "path.step",
    "mode_feature": "path.mode_feat",
}


def chained(k: int, p_out: dict, d_out: dict, model: dict, cfg: dict) -> dict[str, torch.Tensor]:
    """Frame k's head inputs from the perception and drive-path exports (`parity.sh`)."""
    x = {}
    for name, key in INPUT_NAMES.items():
        src = d_out if key.startswith("path.") else p_out
        if f"f{k}.{key}" not in src:
            raise SystemExit(f"the chained exports lack f{k}.{key}")
        x[name] = src[f"f{k}.{key}"].float()
    x["drive_paths"] = x["drive_paths"].reshape(cfg["modes"], 2 * cfg["path_points"])
    x["det_traj"] = x["det_traj"].reshape(model["det_queries"], -1, 2)
    return x


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--perception", metavar="PDIR", help="perception export (export.py) to feed the head")
    ap.add_argument("--drive-path", metavar="DDIR", help="drive-path export (export_drive_path.py) to feed the head")
    a = ap.parse_args()
    if bool(a.perception) != bool(a.drive_path):
        raise SystemExit("--perception and --drive-path go together (the chained graph)")
    p_out = d_out = None
    if a.perception:
        p_out = load_file(os.path.join(a.perception, "expected.safetensors"))
        d_out = load_file(os.path.join(a.drive_path, "drive_path_expected.safetensors"))
    with open(a.config, "rb") as f:
        toml = tomllib.load(f)
    cfg, model = toml["longitudinal"], toml["model"]
    torch.set_grad_enabled(False)
    head = LongitudinalHead(cfg, model["embed_dims"]).eval()
    n = head.load(a.weights)
    g = torch.Generator().manual_seed(toml["weights"]["seed"] * 1009 + 11)
    inputs, expected = {}, {}
    for k in range(FRAMES):
        x = scene(cfg, model, k, g) if p_out is None else chained(k, p_out, d_out, model, cfg)
        for name, v in x.items():
            inputs[f"f{k}.{INPUT_NAMES[name]}"] = v.contiguous().float()
        out, dbg = head(x)
        for name, v in out.items():
            expected[f"f{k}.long.{name}"] = v.clone().contiguous()
        for name, v in dbg.items():
            # stage features of frame 0 only (fixture size); end-of-layer features every frame
            if ".feat_" in name and not name.endswith("feat_ffn") and k > 0:
                continue
            expected[f"f{k}.dbg.{name}"] = v.clone().contiguous()
        # the fixed geometry (both quirk switches "fixed"): final outputs only
        official = dict(head.cfg)
        head.cfg = dict(official, anchor_segments="fixed", path_projection="fixed")
        fixed, _ = head(x)
        head.cfg = official
        for name, v in fixed.items():
            expected[f"f{k}.fixed.long.{name}"] = v.clone().contiguous()
        moved = float((fixed["anchors"] - out["anchors"]).abs().max())
        print(f"frame {k}: light_state {int(out['light_state'])}, scores {out['scores'].flatten()[:5].tolist()}, "
              f"fixed anchors differ by up to {moved:.3f} m")
    os.makedirs(a.out, exist_ok=True)
    save_file(inputs, os.path.join(a.out, "longitudinal_inputs.safetensors"))
    save_file(expected, os.path.join(a.out, "longitudinal_expected.safetensors"))
    size = sum(os.path.getsize(os.path.join(a.out, f"longitudinal_{s}.safetensors")) for s in ("inputs", "expected"))
    print(f"{n} weights loaded; {len(inputs)} inputs, {len(expected)} expected tensors, {size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
