"""Torch reference of the AlignDrive perception graph (parity oracle for the Rust runtime).

Modules: config (TOML), layers (primitives), backbone (ResNet + FPN), deformable (DFA),
head (unified decoder: det, map, motion, instance banks), model (the whole graph), inputs
(synthetic camera rig and images), selfcheck (DFA sampling vs a loop transcription of the CUDA op).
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
