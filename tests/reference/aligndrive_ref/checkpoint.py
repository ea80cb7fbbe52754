"""Loading the perception subset of the one checkpoint (the official module tree).

The file (the Rust generator's, or a converted official checkpoint) holds every head. The
perception graph loads its own tensors **strictly** (each present with its shape, nothing of
its own missing) and accepts exactly the tensors CONTRACT.md gives to the other processes:
`head.motion_plan_head.*`, `head.longitudinal_head.*` and the `head.fusion_model.*` tensors that
are not perception's (`position_embd.weight`, `class_embed.weight`, the plan's fusion ops).
Any other tensor, a missing or mis-shaped own tensor, or a non-finite value is an error
naming the tensor.
"""

from __future__ import annotations

import torch.nn as nn
from safetensors.torch import load_file

OTHER_PREFIXES = ("head.motion_plan_head.", "head.longitudinal_head.", "head.fusion_model.")
"""What the perception graph accepts besides its own tensors."""

PERCEPTION_PREFIXES = ("img_backbone.", "img_neck.", "head.det_head.", "head.map_head.")
DRIVE_PATH_OTHER = PERCEPTION_PREFIXES + ("head.longitudinal_head.", "head.fusion_model.")
"""What the drive-path graph accepts besides its own tensors (it owns part of `fusion_model`)."""


def load_subset(module: nn.Module, path: str, other: tuple[str, ...] = OTHER_PREFIXES) -> dict[str, int]:
    """Strict load of `module`'s state dict from `path`; returns counts (own, other).

    `other`: the prefixes of the other processes' tensors (accepted, ignored); the default is
    perception's view of the checkpoint.

    BN `num_batches_tracked` (int64, unused in eval) is accepted and filled in when absent."""
    sd = load_file(path)
    own = module.state_dict()
    for k, v in own.items():
        if k.endswith("num_batches_tracked") and k not in sd:
            sd[k] = v
    missing = sorted(k for k in own if k not in sd)
    if missing:
        raise ValueError(f"{path}: {len(missing)} tensors of this stage missing, e.g. {missing[:5]}")
    wrong = [(k, tuple(sd[k].shape), tuple(v.shape)) for k, v in own.items() if sd[k].shape != v.shape]
    if wrong:
        raise ValueError(f"{path}: {len(wrong)} tensors with the wrong shape, e.g. "
                         + ", ".join(f"{k} {g} (want {w})" for k, g, w in wrong[:5]))
    bad = [k for k in own if sd[k].is_floating_point() and not bool(sd[k].isfinite().all())]
    if bad:
        raise ValueError(f"{path}: {len(bad)} tensors hold NaN or infinity, e.g. {bad[:5]}")
    foreign = [k for k in sd if k not in own]
    unknown = sorted(k for k in foreign if not k.startswith(other))
    if unknown:
        raise ValueError(f"{path}: {len(unknown)} tensors belong to no process, e.g. {unknown[:5]}")
    module.load_state_dict({k: sd[k] for k in own}, strict=True)
    return {"own": len(own), "other": len(foreign)}
