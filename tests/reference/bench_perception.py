"""Torch timing of the perception reference graph, per module, on the same inputs as Rust.

    python bench_perception.py --config config/default.toml --weights W.safetensors \
        [--frames 3] [--warmup 1] [--threads 2] [--inputs-out INPUTS.safetensors] [--json OUT.json]

Called by `cargo run --release -p aligndrive-model --example bench_perception`, which passes the
generated checkpoint (the same weights as Rust), reads the inputs this script writes
(`--inputs-out`: `make_inputs` for warmup + frames consecutive frames) and merges the JSON into
its table. Without `--weights` the module's random init is used (timing only).

Modules (median over `frames` frames after `warmup` frames, milliseconds):
`backbone` (ResNet, all cameras as one batch), `fpn`, `decoder.b{i}` (layer i of the official
`UnifiedHead` loop, perception half: det and map stages 0 and 1 and, for i >= 1, the fusion
layer's selections and agent_cross_map; the Rust span `decoder_layer{block=i}`), `deformable`
(every deformable-aggregation sampling call of the frame, det and map, all layers:
`sample_aggregate`, the CUDA op's counterpart; the Rust span `deformable_aggregation`; it is part
of the decoder layers), `total` (the whole frame), `other` (total − backbone − fpn − decoder
layers, per frame: bank get/cache and the output decoding).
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

import aligndrive_ref.deformable as dfa_mod  # noqa: E402
from aligndrive_ref import Perception, load_config, make_inputs  # noqa: E402

DFA_TIME = [0.0]


def timed_sample_aggregate(orig):
    def wrapper(*a, **k):
        t = time.perf_counter()
        r = orig(*a, **k)
        DFA_TIME[0] += time.perf_counter() - t
        return r
    return wrapper


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="input seed")
    ap.add_argument("--inputs-out", default=None, help="write the inputs used (safetensors)")
    ap.add_argument("--json", default=None, help="write the result as JSON here (else stdout)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = load_config(args.config)
    model = Perception(cfg).eval()
    if args.weights:
        model.load_weights(args.weights)
    n = args.warmup + args.frames
    inputs = make_inputs(cfg, n, args.seed)
    if args.inputs_out:
        save_file({k: v.contiguous() for k, v in inputs.items()}, args.inputs_out)
    dfa_mod.sample_aggregate = timed_sample_aggregate(dfa_mod.sample_aggregate)
    samples: dict[str, list[float]] = {}
    with torch.no_grad():
        for k in range(n):
            images, proj = inputs[f"f{k}.images"], inputs[f"f{k}.projection"]
            ts, l2g = float(inputs[f"f{k}.timestamp"][0]), inputs[f"f{k}.lidar2global"]
            DFA_TIME[0] = 0.0
            t0 = time.perf_counter()
            c = model.img_backbone(images)
            t1 = time.perf_counter()
            feats = model.img_neck(c)
            t2 = time.perf_counter()
            out, _ = model.head_frame(feats, proj, ts, l2g)
            out["features"] = torch.cat([torch.cat([f[cam].reshape(-1) for f in feats])
                                         for cam in range(images.shape[0])])
            t3 = time.perf_counter()
            row = {"backbone": t1 - t0, "fpn": t2 - t1}
            for b, t in enumerate(model.layer_times):
                row[f"decoder.b{b}"] = t
            row["deformable"] = DFA_TIME[0]
            row["total"] = t3 - t0
            row["other"] = row["total"] - sum(v for key, v in row.items()
                                              if key in ("backbone", "fpn") or key.startswith("decoder."))
            if k >= args.warmup:
                for key, v in row.items():
                    samples.setdefault(key, []).append(v * 1e3)
            print(f"torch frame {k}: {1e3 * (t3 - t0):.1f} ms", file=sys.stderr)
    med = {}
    for key, v in samples.items():
        v = sorted(v)
        med[key] = v[len(v) // 2]
    res = {"threads": torch.get_num_threads(), "frames": args.frames, "warmup": args.warmup,
           "torch": torch.__version__, "median_ms": med}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f)
    else:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
