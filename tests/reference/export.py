"""Export parity fixtures for the Rust perception graph.

    python export.py --config ../../config/tiny.toml --weights /tmp/w.safetensors --out DIR [--frames 2]

Writes DIR/inputs.safetensors (per frame: images, projection, lidar2global, timestamp) and
DIR/expected.safetensors (every perception output per frame, `f{k}.{name}`). `--debug` adds the
per-block intermediates (`f{k}.dbg.*`). The weights come from the Rust generator
(`cargo run --release -p aligndrive-model --example gen_weights -- --config CFG --out W`): one
checkpoint holding perception and planning; the perception subset is loaded strictly, the
planning tensors are allowed (and checked to be planning's).

Modular on purpose: `perception_outputs(cfg, weights, inputs, frames)` returns the dict of
tensors, so other stages (planning) can extend the export.
"""

from __future__ import annotations

import argparse
import os
import sys

import torch
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from aligndrive_ref import Perception, load_config, make_inputs, run_perception  # noqa: E402
from aligndrive_ref.planning import Planning, load_plan_config  # noqa: E402


def planning_keys(config_path: str) -> list[str]:
    """State-dict names of the planning stage at this config (built on the meta device)."""
    with torch.device("meta"):
        return list(Planning(load_plan_config(config_path)).state_dict())


def perception_outputs(cfg, weights: str, inputs, frames: int, allow_unexpected: bool = False,
                       other=None):
    """Loads the weights into the reference graph and runs `frames` frames: (outputs, debug).

    `other`: key names of the other stage that the checkpoint may hold (see `planning_keys`)."""
    model = Perception(cfg).eval()
    model.load_weights(weights, allow_unexpected=allow_unexpected, other=other)
    return run_perception(model, inputs, frames)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="input seed")
    ap.add_argument("--debug", action="store_true", help="also write per-block intermediates")
    ap.add_argument("--allow-unexpected", action="store_true", help="ignore tensors the graph does not own")
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = load_config(args.config)
    inputs = make_inputs(cfg, args.frames, args.seed)
    out, dbg = perception_outputs(cfg, args.weights, inputs, args.frames, args.allow_unexpected,
                                  other=planning_keys(args.config))
    if args.debug:
        out.update(dbg)
    os.makedirs(args.out, exist_ok=True)
    save_file({k: v.contiguous() for k, v in inputs.items()}, os.path.join(args.out, "inputs.safetensors"))
    save_file({k: v.float().clone().contiguous() for k, v in out.items()}, os.path.join(args.out, "expected.safetensors"))
    for k in sorted(out):
        if k.startswith("f0.") and ".dbg." not in k:
            print(f"{k:28s} {tuple(out[k].shape)}  max|x| {out[k].abs().max().item():.4g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
