"""Torch reference of the perception half of the official AlignDrive (parity oracle for the Rust
runtime), written from our reading of `YanhaoWu/AlignDrive` (cited per module).

Modules: config (TOML `[model]`), layers (primitives), backbone (ResNet + FPN), deformable (DFA
and key points), bank (det/map instance banks), heads (det and map `Sparse4DHead`), fusion (the
perception half of `QueryFusion` and the `fusion.*` exports), model (the `UnifiedHead` loop),
checkpoint (strict subset loading), inputs (synthetic rig and images), selfcheck (DFA sampling vs
a loop transcription of the CUDA op).
"""

from .config import ModelCfg, load_config
from .inputs import make_inputs
from .model import Perception

__all__ = ["ModelCfg", "load_config", "make_inputs", "Perception", "run_perception"]


def run_perception(model, inputs, frames):
    """Runs `frames` consecutive frames; returns {f"f{k}.{name}": tensor} (outputs) and debug."""
    out, dbg = {}, {}
    for k in range(frames):
        o, d = model.forward_frame(inputs[f"f{k}.images"], inputs[f"f{k}.projection"],
                                   float(inputs[f"f{k}.timestamp"][0]), inputs[f"f{k}.lidar2global"])
        out.update({f"f{k}.{n}": v for n, v in o.items()})
        dbg.update({f"f{k}.dbg.{n}": v for n, v in d.items()})
    return out, dbg
