"""Self-checks of the reference.

    python -m aligndrive_ref.selfcheck [--config CFG --tsv OFFICIAL.tsv]

1. the grid_sample-based DFA sampling equals a loop transcription of the CUDA op;
2. with `--config/--tsv`: the perception state-dict names and shapes at CFG equal the official
   list's perception tensors (`img_backbone.`, `img_neck.`, `head.det_head.`, `head.map_head.`,
   `head.fusion_model.layers.{6(b-1)+4,+5}.`), no missing, no extra.
"""

import argparse

import torch

from .config import load_config
from .deformable import sample_aggregate, sample_aggregate_naive
from .model import Perception


def check_sampling() -> bool:
    g = torch.Generator().manual_seed(3)
    ncam, c, groups, n, p = 2, 16, 4, 5, 7
    feats = [torch.randn(ncam, c, h, w, generator=g) for h, w in ((8, 12), (4, 6), (2, 3), (1, 2))]
    # include points outside (0,1), on the border band and near edges
    uv = torch.rand(ncam, n, p, 2, generator=g) * 1.4 - 0.2
    uv[0, 0, 0] = torch.tensor([0.0, 0.5])
    uv[0, 0, 1] = torch.tensor([0.999, 0.001])
    w = torch.rand(n, ncam, 4, p, groups, generator=g)
    err = (sample_aggregate(feats, uv, w, groups) - sample_aggregate_naive(feats, uv, w, groups)).abs().max().item()
    print(f"deformable sampling: grid_sample vs CUDA-loop max abs error {err:.3e}")
    return err < 1e-5


def perception_name(name: str) -> bool:
    if name.startswith(("img_backbone.", "img_neck.", "head.det_head.", "head.map_head.")):
        return True
    parts = name.split(".")
    return name.startswith("head.fusion_model.layers.") and int(parts[3]) % 6 in (4, 5)


def check_names(config: str, tsv: str) -> bool:
    with torch.device("meta"):
        ours = {k: tuple(v.shape) for k, v in Perception(load_config(config)).state_dict().items()}
    want = {}
    for line in open(tsv):
        if line.startswith("#") or line.startswith("name\t") or not line.strip():
            continue
        name, shape = line.split("\t")[:2]
        if perception_name(name):
            want[name] = tuple(int(x) for x in shape.strip("[]").split(",") if x)
    missing = [k for k in want if k not in ours]
    extra = [k for k in ours if k not in want]
    wrong = [k for k in want if k in ours and ours[k] != want[k]]
    print(f"perception names vs {tsv}: official {len(want)}, ours {len(ours)}, missing {len(missing)} "
          f"{missing[:3]}, extra {len(extra)} {extra[:3]}, wrong shape {len(wrong)} {wrong[:3]}")
    return not (missing or extra or wrong)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config")
    ap.add_argument("--tsv")
    args = ap.parse_args()
    ok = check_sampling()
    if args.config and args.tsv:
        ok = check_names(args.config, args.tsv) and ok
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
