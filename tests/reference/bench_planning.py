"""Torch timing of the planning reference graph, per block, on the same inputs as Rust.

    python bench_planning.py --config config/default.toml [--weights W.safetensors] [--iters 20]
        [--warmup 2] [--threads 2] [--inputs-out INPUTS.safetensors] [--json OUT.json]

Called by `cargo run --release -p aligndrive-model --example bench_planning`, which passes the
generated planning checkpoint (the same weights as Rust), reads the inputs this script writes
(`--inputs-out`: seeded synthetic perception outputs of `export_planning.synthetic_perception`,
frame 0, keys of `planning_inputs.safetensors`) and merges the JSON into its table.

Keys (median milliseconds over `iters` calls after `warmup`, the same frame every call, memory
carried): `drive_path.b{i}` (Rust's `DrivePath::block_times` split: block 0 includes the query
construction), `drive_path` (the stage), `agents`, `longitudinal.b{k}`, `longitudinal`,
`selection`, `pid`, `total`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import export_planning as ep  # noqa: E402
from aligndrive_ref.planning import NUM_COMMANDS, Planning, PidController, load_plan_config  # noqa: E402

COMMAND, TARGET, SPEED = 3, (1.0, 20.0), 4.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--inputs-out", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_plan_config(args.config)
    model = Planning(cfg).eval()
    if args.weights:
        model.load_weights(args.weights)
    head = model.head.onedecoder_head
    per = ep.synthetic_perception(cfg, cfg.seed)
    command = torch.zeros(NUM_COMMANDS)
    command[COMMAND] = 1.0
    if args.inputs_out:
        t = {f"f0.{n}": per[f"f0.{n}"].contiguous() for n in ep.PERCEPTION_KEYS}
        t["f0.projection"] = per["f0.projection"].contiguous()
        t["f0.command"] = command
        t["f0.target_point"] = torch.tensor(TARGET, dtype=torch.float32)
        t["f0.speed"] = torch.tensor([SPEED], dtype=torch.float32)
        save_file(t, args.inputs_out)
    p = {n: per[f"f0.{n}"] for n in ep.PERCEPTION_KEYS}
    p["projection"] = per["f0.projection"]
    p["features"] = ep.split_features(cfg, per["f0.features"])
    p["image_wh"] = torch.tensor([cfg.image_width, cfg.image_height], dtype=torch.float32)
    p["command"] = command
    p["target_point"] = torch.tensor(TARGET, dtype=torch.float32)
    pid = PidController(cfg.pid)
    samples: dict[str, list[float]] = {}
    with torch.no_grad():
        for it in range(args.warmup + args.iters):
            dbg = {}
            t0 = time.perf_counter()
            paths, ps, pf, pe = head.drive_path(p, dbg)
            t1 = time.perf_counter()
            agents = head.agent_embed(p, dbg)
            t2 = time.perf_counter()
            disps, ls = head.longitudinal(paths[-1], pf, pe, agents, p, dbg)
            t3 = time.perf_counter()
            sel = head.select(paths[-1], ps[-1], disps[-1], ls[-1], p, dbg)
            t4 = time.perf_counter()
            pid.step(sel["displacement"], sel["path"], SPEED)
            t5 = time.perf_counter()
            if it < args.warmup:
                continue
            row = {"drive_path": t1 - t0, "agents": t2 - t1, "longitudinal": t3 - t2, "selection": t4 - t3,
                   "pid": t5 - t4, "total": t4 - t0}
            row.update({f"drive_path.b{b}": v for b, v in enumerate(head.path_block_times)})
            row.update({f"longitudinal.b{k}": v for k, v in enumerate(head.long_block_times)})
            for k, v in row.items():
                samples.setdefault(k, []).append(v * 1e3)
    med = {k: sorted(v)[len(v) // 2] for k, v in samples.items()}
    res = {"threads": torch.get_num_threads(), "iters": args.iters, "torch": torch.__version__, "median_ms": med}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f)
    else:
        print(json.dumps(res))


if __name__ == "__main__":
    main()
