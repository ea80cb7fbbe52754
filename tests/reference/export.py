"""Export parity fixtures for the Rust perception graph (the official perception half).

    python export.py --config ../../config/tiny.toml --weights W.safetensors --out DIR [--frames 2] [--debug]

Writes DIR/inputs.safetensors (per frame k: `f{k}.images`, `f{k}.projection`,
`f{k}.lidar2global`, `f{k}.timestamp`) and DIR/expected.safetensors (every perception output per
frame, `f{k}.<name>` with the CONTRACT.md names; `--debug` adds the per-layer intermediates
`f{k}.dbg.*`, see README.md). The weights come from the Rust generator (`cargo run --release -p
aligndrive-model --example gen_weights -- --config CFG --out W`): one checkpoint of every head;
the perception subset is loaded strictly, the other processes' tensors are allowed by name.

`perception_outputs(cfg, weights, inputs, frames)` returns the dicts, so the drive-path,
longitudinal and selection exports can chain on torch's perception outputs of the same frames.
"""

from __future__ import annotations

import argparse
import os
import sys

import torch
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from aligndrive_ref import Perception, load_config, make_inputs, run_perception  # noqa: E402


def perception_outputs(cfg, weights: str, inputs, frames: int):
    """Loads the weights into the reference graph and runs `frames` frames: (outputs, debug)."""
    model = Perception(cfg).eval()
    model.load_weights(weights)
    return run_perception(model, inputs, frames)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="input seed")
    ap.add_argument("--debug", action="store_true", help="also write the per-layer intermediates")
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = load_config(args.config)
    inputs = make_inputs(cfg, args.frames, args.seed)
    out, dbg = perception_outputs(cfg, args.weights, inputs, args.frames)
    if args.debug:
        out.update(dbg)
    os.makedirs(args.out, exist_ok=True)
    save_file({k: v.contiguous() for k, v in inputs.items()}, os.path.join(args.out, "inputs.safetensors"))
    save_file({k: v.float().clone().contiguous() for k, v in out.items()},
              os.path.join(args.out, "expected.safetensors"))
    last = args.frames - 1
    for k in sorted(out):
        if k.startswith(f"f{last}.") and ".dbg." not in k:
            print(f"{k:28s} {tuple(out[k].shape)}  max|x| {out[k].abs().max().item():.4g}")
    s = out[f"f{last}.det.score"]
    print(f"f{last} det.score: max {s.max().item():.3f} median {s.median().item():.3f} "
          f"min {s.min().item():.3f}; temp_valid {out[f'f{last}.fusion.temp_valid'].item():.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
