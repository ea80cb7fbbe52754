"""Loading one stage's subset of the one generated checkpoint (perception + planning).

`cargo run --release -p aligndrive-model --example gen_weights` writes a single file holding both
stages (shared tensors once). Each torch module loads its own key set **strictly** (every own
tensor present, right shape) and accepts the other stage's tensors; anything that belongs to
neither stage is an error unless `allow_unexpected`.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch.nn as nn
from safetensors.torch import load_file


def load_subset(module: nn.Module, path: str, other: Iterable[str] | None = None,
                allow_unexpected: bool = False) -> dict[str, int]:
    """Strict load of `module`'s state dict from `path`; returns counts (own, other, unknown).

    `other`: the key names of the other stage (allowed, ignored). With `other=None` every
    non-own tensor is ignored (the loose behaviour). BN's `num_batches_tracked` buffers (unused
    in eval, never written by the Rust generator) are filled in when absent.
    """
    sd = load_file(path)
    own = module.state_dict()
    for k, v in own.items():
        if k.endswith("num_batches_tracked") and k not in sd:
            sd[k] = v
    foreign = [k for k in sd if k not in own]
    allowed = set(other) if other is not None else None
    unknown = [k for k in foreign if allowed is not None and k not in allowed]
    if unknown and not allow_unexpected:
        raise ValueError(f"{path}: {len(unknown)} tensors belong to neither stage, e.g. {sorted(unknown)[:5]}")
    module.load_state_dict({k: v for k, v in sd.items() if k in own}, strict=True)
    return {"own": len(own), "other": len(foreign) - len(unknown), "unknown": len(unknown)}
