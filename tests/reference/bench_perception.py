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

With `--variants` the trunk and the FPN are also timed (same images, same weights, same thread
count) as PyTorch fp32 channels-last, PyTorch bf16 channels-last (weights and activations bf16)
and ONNX Runtime fp32 (the fp32 trunk and trunk+FPN exported with `torch.onnx.export`, run by
`onnxruntime.InferenceSession` with `intra_op_num_threads = --threads`, all graph optimisations;
the ORT FPN time is trunk+FPN minus trunk). The JSON then has `variants` (name → backbone/fpn
medians, ms) and `flops` (the trunk's and the FPN's FLOPs, 2 x multiply-adds of every conv,
counted with forward hooks). A variant whose package is missing is reported as skipped with the
reason (`parity.sh` and `.ci/run` install onnxruntime and onnx into the venv).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings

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
    ap.add_argument("--variants", action="store_true",
                    help="also time trunk/FPN as torch fp32/bf16 channels-last and ONNX Runtime fp32")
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
    if args.variants:
        images = [inputs[f"f{k}.images"] for k in range(n)]
        res["flops"] = conv_flops(model, images[0])
        res["variants"], res["skipped"] = trunk_variants(model, images, args.warmup, args.threads)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f)
    else:
        print(json.dumps(res))
    return 0


def med_ms(v: list[float]) -> float:
    v = sorted(v)
    return 1e3 * v[len(v) // 2]


def conv_flops(model, images) -> dict[str, float]:
    """2 x multiply-adds of every Conv2d in the trunk and in the FPN on `images`."""
    count = {"backbone": 0.0, "fpn": 0.0}
    hooks = []
    for part, mod in (("backbone", model.img_backbone), ("fpn", model.img_neck)):
        for m in mod.modules():
            if isinstance(m, torch.nn.Conv2d):
                def hook(m, _inp, out, part=part):
                    k = m.in_channels // m.groups * m.kernel_size[0] * m.kernel_size[1]
                    count[part] += 2.0 * k * out.numel()
                hooks.append(m.register_forward_hook(hook))
    with torch.no_grad():
        model.img_neck(model.img_backbone(images))
    for h in hooks:
        h.remove()
    return count


def trunk_variants(model, images, warmup: int, threads: int):
    """Trunk / FPN medians (ms) of the channels-last torch variants and of ONNX Runtime fp32."""
    import copy
    import tempfile
    out, skipped = {}, {}
    trunk, neck = model.img_backbone, model.img_neck

    def time_torch(bb, nk, cast):
        tb, tf = [], []
        with torch.no_grad():
            for k, img in enumerate(images):
                x = cast(img)
                t0 = time.perf_counter()
                c = bb(x)
                t1 = time.perf_counter()
                nk(c)
                t2 = time.perf_counter()
                if k >= warmup:
                    tb.append(t1 - t0)
                    tf.append(t2 - t1)
        return {"backbone": med_ms(tb), "fpn": med_ms(tf)}

    cl = torch.channels_last
    bb32, nk32 = copy.deepcopy(trunk).to(memory_format=cl), copy.deepcopy(neck).to(memory_format=cl)
    out["torch_fp32_cl"] = time_torch(bb32, nk32, lambda x: x.contiguous(memory_format=cl))
    bb16 = copy.deepcopy(trunk).to(dtype=torch.bfloat16, memory_format=cl)
    nk16 = copy.deepcopy(neck).to(dtype=torch.bfloat16, memory_format=cl)
    out["torch_bf16_cl"] = time_torch(
        bb16, nk16, lambda x: x.to(torch.bfloat16).contiguous(memory_format=cl))
    del bb32, nk32, bb16, nk16
    try:
        import onnxruntime as ort
    except ImportError as e:
        skipped["ort_fp32"] = f"onnxruntime not installed in this venv ({e}); run parity.sh once"
        return out, skipped

    class TrunkFpn(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.bb, self.nk = trunk, neck

        def forward(self, x):
            return tuple(self.nk(self.bb(x)))

    class Trunk(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.bb = trunk

        def forward(self, x):
            return tuple(self.bb(x))

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sessions = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, mod in (("trunk", Trunk()), ("trunk_fpn", TrunkFpn())):
            path = os.path.join(tmp, f"{name}.onnx")
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", DeprecationWarning)
                    torch.onnx.export(mod.eval(), (images[0],), path, input_names=["x"],
                                      opset_version=17, dynamo=False)
            except Exception as e:  # noqa: BLE001 - reported, the other variants stand
                skipped["ort_fp32"] = f"torch.onnx.export failed: {e}"
                return out, skipped
            sessions[name] = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
    # Interleaved per frame, so that a change of machine load hits both alike (FPN = difference).
    samples = {name: [] for name in sessions}
    for k, img in enumerate(images):
        feed = {"x": img.numpy()}
        for name, sess in sessions.items():
            t0 = time.perf_counter()
            sess.run(None, feed)
            if k >= warmup:
                samples[name].append(time.perf_counter() - t0)
    times = {name: med_ms(v) for name, v in samples.items()}
    print(f"ort trunk {times['trunk']:.1f} ms, trunk+FPN {times['trunk_fpn']:.1f} ms",
          file=sys.stderr)
    out["ort_fp32"] = {"backbone": times["trunk"], "fpn": times["trunk_fpn"] - times["trunk"]}
    out["versions"] = {"torch": torch.__version__, "onnxruntime": ort.__version__}
    return out, skipped


if __name__ == "__main__":
    raise SystemExit(main())
