"""Torch timing of the planning reference graph (random weights, synthetic perception outputs).

Called by `cargo run --release -p aligndrive-model --example bench_planning`; prints one line per
stage (median milliseconds).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import export_planning as ep  # noqa: E402
from aligndrive_ref.planning import Planning, load_plan_config  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    cfg = load_plan_config(args.config)
    head = Planning(cfg).eval().head.onedecoder_head
    per = ep.synthetic_perception(cfg, cfg.seed)
    p = {n: per[f"f0.{n}"] for n in ep.PERCEPTION_KEYS}
    p["projection"] = per["f0.projection"]
    p["features"] = ep.split_features(cfg, per["f0.features"])
    p["image_wh"] = torch.tensor([cfg.image_width, cfg.image_height], dtype=torch.float32)
    p["command"] = torch.nn.functional.one_hot(torch.tensor(3), 6).float()
    p["target_point"] = torch.tensor([1.0, 20.0])
    stages = {"drive_path": [], "agents": [], "longitudinal": [], "selection": [], "total": []}
    with torch.no_grad():
        for it in range(args.iters + 2):
            dbg = {}
            t0 = time.perf_counter()
            paths, ps, pf, pe = head.drive_path(p, dbg)
            t1 = time.perf_counter()
            agents = head.agent_embed(p, dbg)
            t2 = time.perf_counter()
            disps, ls = head.longitudinal(paths[-1], pf, pe, agents, p, dbg)
            t3 = time.perf_counter()
            head.select(paths[-1], ps[-1], disps[-1], ls[-1], p, dbg)
            t4 = time.perf_counter()
            if it >= 2:
                for k, v in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
                    stages[k].append(v * 1e3)
    for k, v in stages.items():
        v.sort()
        print(f"  torch {k:12s} {v[len(v) // 2]:8.3f} ms  ({torch.get_num_threads()} threads)")


if __name__ == "__main__":
    main()
