"""Self-check: the grid_sample-based DFA sampling equals a loop transcription of the CUDA op.

Run: `python -m aligndrive_ref.selfcheck` from tests/reference.
"""

import torch

from .deformable import sample_aggregate, sample_aggregate_naive


def main() -> int:
    g = torch.Generator().manual_seed(3)
    ncam, c, groups, n, p = 2, 16, 4, 5, 7
    feats = [torch.randn(ncam, c, h, w, generator=g) for h, w in ((8, 12), (4, 6), (2, 3), (1, 2))]
    # include points outside (0,1), on the border band and near edges
    uv = torch.rand(ncam, n, p, 2, generator=g) * 1.4 - 0.2
    uv[0, 0, 0] = torch.tensor([0.0, 0.5])
    uv[0, 0, 1] = torch.tensor([0.999, 0.001])
    w = torch.rand(n, ncam, 4, p, groups, generator=g)
    a = sample_aggregate(feats, uv, w, groups)
    b = sample_aggregate_naive(feats, uv, w, groups)
    err = (a - b).abs().max().item()
    print(f"deformable sampling: grid_sample vs CUDA-loop max abs error {err:.3e}")
    return 0 if err < 1e-5 else 1


if __name__ == "__main__":
    raise SystemExit(main())
