"""Export parity fixtures for the Rust drive-path predictor (`aligndrive_model::drive_path`).

    python export_drive_path.py --config ../../config/tiny.toml --weights W --out DIR [--frames 2]

W is the one checkpoint of the whole graph from the Rust generator (`cargo run --release -p
aligndrive-model --example gen_weights -- --config CFG --out W`); the drive-path tensors are
loaded strictly (every tensor of both prefixes present with its shape; the other processes'
tensors are accepted and ignored, anything else is an error). Seeded synthetic inputs for `frames` frames 0.1 s apart (the official
10 Hz): FPN feature maps of the config's shapes, the synthetic camera rig's projection, the
`fusion.*` tensors (the first frame without det memory, `temp_valid = 0`, later ones with),
command, near/far route points and ego speed (passed through). Writes
DIR/drive_path_inputs.safetensors and DIR/drive_path_expected.safetensors: every output
(`f{k}.path.*`, `f{k}.history_cleared`) and every per-layer tensor (`f{k}.dbg.*`).

`--perception PDIR` (the chained graph, `parity.sh`): the FPN features, the `fusion.*` tensors,
the projection and the timestamps of each frame come from the torch perception export in PDIR
(`export.py`: `inputs.safetensors`, `expected.safetensors`) instead of synthetic ones; command,
route points and ego speed stay the seeded ones. The written files have the same keys.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from aligndrive_ref.checkpoint import DRIVE_PATH_OTHER, load_subset  # noqa: E402
from aligndrive_ref.drive_path import FPN_LEVELS, DrivePathRef, load_drive_path_config  # noqa: E402
from aligndrive_ref.inputs import RIG, camera_projection  # noqa: E402

COMMANDS = (2, 4)  # per frame, cycled
TP = (((1.5, 12.0), (-3.0, 45.0)), ((1.3, 11.2), (-3.2, 44.1)))


def rig_projection(cfg) -> torch.Tensor:
    """The synthetic rig's projections `[Ncam, 4, 4]` (lidar -> network-size image)."""
    proj = np.stack([camera_projection(yaw, fov, cfg.image_width, cfg.image_height)
                     for _, yaw, fov in RIG[:cfg.cameras]])
    return torch.tensor(proj, dtype=torch.float32)


def frame_features(cfg, g: torch.Generator) -> dict[str, torch.Tensor]:
    """One frame's FPN maps `features.l{lvl}` `[Ncam, C, H_l, W_l]`: smooth noise plus fine noise."""
    c, ncam, out = cfg.embed_dims, cfg.cameras, {}
    for lvl in range(FPN_LEVELS):
        h, w = cfg.level_hw(lvl)
        coarse = torch.randn(ncam, c, max(h // 2, 1), max(w // 2, 1), generator=g)
        fine = torch.randn(ncam, c, h, w, generator=g) * 0.3
        out[f"features.l{lvl}"] = (F.interpolate(coarse, size=(h, w), mode="bilinear",
                                                 align_corners=False) + fine).contiguous()
    return out


def frame_tensors(cfg, g: torch.Generator, k: int, proj: torch.Tensor) -> dict[str, torch.Tensor]:
    """Frame k's other inputs: projection, `fusion.*` (no det memory at k = 0), navigation,
    ego speed and timestamp (0.1 s apart)."""
    c = cfg.embed_dims
    fl, fa, fm = cfg.layers - 1, cfg.fusion_agents, cfg.fusion_map
    near, far = TP[k % len(TP)]
    return {
        "projection": proj.clone(),
        "fusion.agent_feat": torch.randn(fl, fa, c, generator=g),
        "fusion.agent_embed": torch.randn(fl, fa, c, generator=g),
        "fusion.agent_dist": torch.rand(fl, fa, generator=g) * 40,
        "fusion.map_feat": torch.randn(fl, fm, c, generator=g),
        "fusion.map_embed": torch.randn(fl, fm, c, generator=g),
        "fusion.map_dist": torch.rand(fl, fm, generator=g) * 30,
        "fusion.temp_feat": torch.randn(fa, c, generator=g),
        "fusion.temp_embed": torch.randn(fa, c, generator=g),
        "fusion.temp_dist": torch.rand(fa, generator=g) * 40,
        "fusion.temp_valid": torch.tensor([0.0 if k == 0 else 1.0]),
        "nav.command": torch.tensor([float(COMMANDS[k % len(COMMANDS)])]),
        "nav.tp_near": torch.tensor(near, dtype=torch.float32),
        "nav.tp_far": torch.tensor(far, dtype=torch.float32),
        "ego.speed": torch.tensor([4.2 + 0.1 * k]),
        "timestamp": torch.tensor([0.1 * k], dtype=torch.float64),
    }


def input_generator(seed: int) -> torch.Generator:
    """The generator of `make_inputs` (and of `bench_planning.py`'s drive-path inputs)."""
    return torch.Generator().manual_seed(1000 + seed)


def make_inputs(cfg, frames: int, seed: int) -> dict[str, torch.Tensor]:
    g = input_generator(seed)
    proj = rig_projection(cfg)
    out = {"image_wh": torch.tensor([float(cfg.image_width), float(cfg.image_height)])}
    for k in range(frames):
        p = f"f{k}."
        out.update({p + n: v for n, v in frame_features(cfg, g).items()})
        out.update({p + n: v for n, v in frame_tensors(cfg, g, k, proj).items()})
    return out


FUSION = ("agent_feat", "agent_embed", "agent_dist", "map_feat", "map_embed", "map_dist",
          "temp_feat", "temp_embed", "temp_dist", "temp_valid")


def from_perception(cfg, inputs: dict[str, torch.Tensor], pdir: str, frames: int) -> None:
    """Replaces the synthetic perception tensors of `inputs` by the perception export's."""
    from safetensors.torch import load_file
    p_in = load_file(os.path.join(pdir, "inputs.safetensors"))
    p_out = load_file(os.path.join(pdir, "expected.safetensors"))
    if f"f{frames - 1}.features" not in p_out:
        raise SystemExit(f"{pdir}: the perception export has fewer than {frames} frames")
    c, ncam = cfg.embed_dims, cfg.cameras
    for k in range(frames):
        p = f"f{k}."
        flat, off = p_out[p + "features"], 0
        levels = [[] for _ in range(FPN_LEVELS)]
        for _cam in range(ncam):  # per camera, per level [C, h, w] (export.py's layout)
            for lvl in range(FPN_LEVELS):
                h, w = cfg.level_hw(lvl)
                levels[lvl].append(flat[off:off + c * h * w].reshape(c, h, w))
                off += c * h * w
        if off != flat.numel():
            raise SystemExit(f"{pdir}: {p}features has {flat.numel()} values, the config needs {off}")
        for lvl in range(FPN_LEVELS):
            inputs[p + f"features.l{lvl}"] = torch.stack(levels[lvl]).contiguous()
        inputs[p + "projection"] = p_in[p + "projection"].float()
        inputs[p + "timestamp"] = p_in[p + "timestamp"].double()
        for n in FUSION:
            inputs[p + "fusion." + n] = p_out[p + "fusion." + n].float()


def run(cfg, weights: str, inputs, frames: int):
    model = DrivePathRef(cfg).eval()
    load_subset(model, weights, other=DRIVE_PATH_OTHER)
    res = {}
    for k in range(frames):
        p = f"f{k}."
        feats = [inputs[p + f"features.l{lvl}"] for lvl in range(FPN_LEVELS)]
        fusion = {n: inputs[p + "fusion." + n] for n in
                  ("agent_feat", "agent_embed", "agent_dist", "map_feat", "map_embed", "map_dist",
                   "temp_feat", "temp_embed", "temp_dist")}
        fusion["temp_valid"] = bool(inputs[p + "fusion.temp_valid"][0] > 0.5)
        out, dbg = model.forward_frame(
            feats, inputs[p + "projection"], inputs["image_wh"], fusion,
            int(inputs[p + "nav.command"][0]), inputs[p + "nav.tp_near"].tolist(),
            inputs[p + "nav.tp_far"].tolist(), float(inputs[p + "timestamp"][0]))
        res.update({p + n: v for n, v in out.items()})
        res.update({p + "dbg." + n: v for n, v in dbg.items()})
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="input seed")
    ap.add_argument("--perception", metavar="PDIR",
                    help="take features, fusion.*, projection and timestamps from this perception export")
    args = ap.parse_args()
    torch.manual_seed(0)
    cfg = load_drive_path_config(args.config)
    inputs = make_inputs(cfg, args.frames, args.seed)
    if args.perception:
        from_perception(cfg, inputs, args.perception, args.frames)
    out = run(cfg, args.weights, inputs, args.frames)
    os.makedirs(args.out, exist_ok=True)
    save_file({k: v.contiguous() for k, v in inputs.items()},
              os.path.join(args.out, "drive_path_inputs.safetensors"))
    save_file({k: v.float().clone().contiguous() for k, v in out.items()},
              os.path.join(args.out, "drive_path_expected.safetensors"))
    for k in sorted(out):
        if ".dbg." not in k:
            print(f"{k:24s} {tuple(out[k].shape)}  max|x| {out[k].abs().max().item():.4g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
