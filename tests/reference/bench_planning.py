"""Torch timing of the planning reference graph (drive path, longitudinal head, selection), per
module, on the same inputs as Rust.

    python bench_planning.py --config config/default.toml --weights W.safetensors \
        [--iters 20] [--warmup 2] [--threads 2] [--inputs-out INPUTS.safetensors] [--json OUT.json]

Called by `cargo run --release -p aligndrive-model --example bench_planning`, which passes the
generated checkpoint (the same weights as Rust), reads the inputs this script writes
(`--inputs-out`) and merges the JSON into its table. Without `--weights` the modules' random
init is used (timing only).

Inputs, `warmup + iters` consecutive calls 0.1 s apart (the drive path's plan history and its
time check see a 10 Hz drive):
- drive path (`DrivePathRef`): `export_drive_path.py`'s seeded inputs (`frame_tensors`: the
  rig's projection, `fusion.*`, command, route points, ego speed); the FPN maps
  (`frame_features`, ~115 MB at default) are drawn once and shared by every call (the sampling
  cost does not depend on their values). Written as `features.l{lvl}`, `image_wh` and
  `f{k}.dp.<name>`.
- longitudinal head: `export_longitudinal.py`'s scene (its two variants alternating, fresh noise
  every call), written as `f{k}.long.<input>` (`det.anchor`, ..., `path.step`,
  `path.mode_feat`).
- selection (`select`, `[selection]` of the config, not stuck): this call's torch longitudinal
  outputs (candidates, scores, agent corners / confidence / class, light state), the scene's
  drive paths, the drive path's mode logits and the call's ego speed, written as
  `f{k}.sel.<input>`, so both sides select on the same tensors.

Modules (median over `iters` calls after `warmup`, milliseconds): `dp.b{i}` (decoder layer i
of `head.motion_plan_head` with the fusion between its stages; the Rust span
`drive_path_layer{layer=i}`), `dp.total` (the whole `forward_frame`), `dp.other` (total − layers:
history get and cache, navigation embedding, outputs), `long.b{i}` (layer i of the head; Rust
`longitudinal_layer{layer=i}`), `long.op.<op>` (one op group summed over the layers:
reference / agents / map / temporal / ffn / refine, Rust `longitudinal_<op>`), `long.total`,
`long.other` (total − layers: speed anchors, agent and map preparation, outputs), `sel`, and
`planning.total` (the three summed per call).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import tomllib

import torch
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from aligndrive_ref.checkpoint import DRIVE_PATH_OTHER, load_subset  # noqa: E402
from aligndrive_ref.drive_path import FPN_LEVELS, DrivePathRef, load_drive_path_config  # noqa: E402
from aligndrive_ref.longitudinal import LongitudinalHead  # noqa: E402
from aligndrive_ref.selection import SelectionCfg, select  # noqa: E402
from export_drive_path import frame_features, frame_tensors, input_generator, rig_projection  # noqa: E402
from export_longitudinal import INPUT_NAMES, scene  # noqa: E402

FUSION = ("agent_feat", "agent_embed", "agent_dist", "map_feat", "map_embed", "map_dist",
          "temp_feat", "temp_embed", "temp_dist")


def selection_cfg(raw: dict) -> SelectionCfg:
    """`[selection]` of the config as the reference's `SelectionCfg` (keys it does not model,
    e.g. `preferred_candidate`, are left out)."""
    names = {f.name for f in dataclasses.fields(SelectionCfg)}
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in raw.items() if k in names}
    return SelectionCfg(**kw)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="input seed")
    ap.add_argument("--inputs-out", default=None, help="write the inputs used (safetensors)")
    ap.add_argument("--json", default=None, help="write the result as JSON here (else stdout)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    torch.set_grad_enabled(False)
    with open(args.config, "rb") as f:
        raw = tomllib.load(f)
    dcfg = load_drive_path_config(args.config)
    lcfg, model_cfg = raw["longitudinal"], raw["model"]
    dp = DrivePathRef(dcfg).eval()
    head = LongitudinalHead(lcfg, model_cfg["embed_dims"]).eval()
    if args.weights:
        load_subset(dp, args.weights, other=DRIVE_PATH_OTHER)
        head.load(args.weights)
    scfg = selection_cfg(raw.get("selection", {}))
    n = args.warmup + args.iters

    g = input_generator(args.seed)
    proj = rig_projection(dcfg)
    feats_named = frame_features(dcfg, g)
    feats = [feats_named[f"features.l{lvl}"] for lvl in range(FPN_LEVELS)]
    image_wh = torch.tensor([float(dcfg.image_width), float(dcfg.image_height)])
    inputs = {"image_wh": image_wh, **feats_named}
    gl = torch.Generator().manual_seed(raw["weights"]["seed"] * 1009 + 11)
    m, t = lcfg["modes"], lcfg["path_points"]

    samples: dict[str, list[float]] = {}
    for k in range(n):
        p = f"f{k}."
        d = frame_tensors(dcfg, g, k, proj)
        x = scene(lcfg, model_cfg, k % 2, gl)
        inputs.update({p + "dp." + name: v for name, v in d.items()})
        inputs.update({p + "long." + INPUT_NAMES[name]: v.float() for name, v in x.items()})
        fusion = {name: d["fusion." + name] for name in FUSION}
        fusion["temp_valid"] = bool(d["fusion.temp_valid"][0] > 0.5)

        t0 = time.perf_counter()
        dout, _ = dp.forward_frame(feats, d["projection"], image_wh, fusion, int(d["nav.command"][0]),
                                   d["nav.tp_near"].tolist(), d["nav.tp_far"].tolist(),
                                   float(d["timestamp"][0]))
        t1 = time.perf_counter()
        lout, _ = head(x)
        t2 = time.perf_counter()
        sel_in = {
            "mode_logits": dout["path.logits"],
            "candidates": lout["candidates"],
            "scores": lout["scores"],
            "drive_paths": x["drive_paths"].reshape(m, t, 2),
            "agent_corners": lout["agent_corners"],
            "agent_confidence": lout["agent_confidence"],
            "agent_class": lout["agent_class"].float(),
            "light_state": lout["light_state"].float(),
            "ego_speed": d["ego.speed"],
        }
        t3 = time.perf_counter()
        select(sel_in, scfg, False)
        t4 = time.perf_counter()
        inputs.update({p + "sel." + name: v.float().clone() for name, v in sel_in.items()})

        row = {f"dp.b{i}": v for i, v in enumerate(dp.layer_times)}
        row["dp.total"] = t1 - t0
        row["dp.other"] = row["dp.total"] - sum(dp.layer_times)
        layers = [v for key, v in head.times.items() if key.startswith("layer")]
        row.update({f"long.b{i}": v for i, v in enumerate(layers)})
        row.update({"long." + key: v for key, v in head.times.items() if key.startswith("op.")})
        row["long.total"] = t2 - t1
        row["long.other"] = row["long.total"] - sum(layers)
        row["sel"] = t4 - t3
        row["planning.total"] = row["dp.total"] + row["long.total"] + row["sel"]
        if k >= args.warmup:
            for key, v in row.items():
                samples.setdefault(key, []).append(v * 1e3)
        print(f"torch call {k}: drive path {1e3 * row['dp.total']:.1f} ms, longitudinal "
              f"{1e3 * row['long.total']:.1f} ms, selection {1e3 * row['sel']:.2f} ms", file=sys.stderr)
    if args.inputs_out:
        save_file({key: v.contiguous() for key, v in inputs.items()}, args.inputs_out)
    med = {}
    for key, v in samples.items():
        v = sorted(v)
        med[key] = v[len(v) // 2]
    res = {"threads": torch.get_num_threads(), "iters": args.iters, "warmup": args.warmup,
           "torch": torch.__version__, "median_ms": med}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f)
    else:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
