#!/usr/bin/env python3
"""Reads plans and control commands from a running AlignDrive-RT pipeline.

    # terminal 1: the pipeline
    target/release/aligndrive run --config config/tiny.toml --frames 100
    # terminal 2: this script (same configuration, same ALIGNDRIVE_* prefixes)
    PYTHONPATH=tools/python python tools/python/examples/read_plan.py \
        --config config/tiny.toml --aligndrive target/release/aligndrive --plans 5

For every plan: its frame id, validity, the selected drive path and speed candidate, the
first waypoints, and control's first command about that plan (the one `aligndrive run`'s
progress line shows). `--json` prints one JSON object per plan instead (what
services/tests/pyclient.rs checks against the pipeline's own output).
"""

import argparse
import json
import sys
import time

import numpy as np

from aligndrive_client import Client, Contract

PLAN, COMMAND = "longitudinal/plan", "control/command"


def plan_record(msg, contract):
    """What the script reports about one plan."""
    t = msg.tensors
    return {
        "frame_id": msg.frame_id,
        "sensor_time_ns": msg.header["sensor_time_ns"],
        "valid": msg.valid,
        "reasons": msg.reasons,
        "layout_id": f"{msg.header['layout_id']:#018x}",
        "shapes": {k: list(v.shape) for k, v in t.items()},
        "finite": {k: bool(np.isfinite(v).all()) for k, v in t.items()},
        "mode": float(t["mode"][0]),
        "candidate": float(t["candidate"][0]),
        "light_state": float(t["long.light_state"][0]),
        "scene_light": [float(x) for x in t["scene.light"]],
        "waypoints": t["waypoints"].astype(float).tolist(),
        "command": None,
    }


def command_record(msg):
    """What the script reports about one command."""
    f = msg.fields
    return {
        "plan_frame_id": f["plan_frame_id"],
        "sensor_time_ns": msg.header["sensor_time_ns"],
        "frame_id": msg.frame_id,
        **{k: float(f[k]) for k in ("steer", "throttle", "brake", "accel", "target_speed")},
        "mode": f["mode"],
        "law_step": f["law_step"],
        "reason": f["reason"],
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--contract", help="a document from `aligndrive contracts --out FILE`")
    ap.add_argument("--config", help="the pipeline's configuration (runs `aligndrive contracts --json`)")
    ap.add_argument("--aligndrive", default="aligndrive", help="the aligndrive binary")
    ap.add_argument("--plans", type=int, default=5, help="plans to read")
    ap.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the pipeline and each plan")
    ap.add_argument("--json", action="store_true", help="one JSON object per plan")
    a = ap.parse_args()

    contract = Contract.load(a.contract) if a.contract else Contract.from_command(a.config, a.aligndrive)
    client = Client(contract)
    plans = client.subscribe(PLAN, timeout=a.timeout)
    commands = client.subscribe(COMMAND, timeout=a.timeout)
    print(f"subscribed to {plans.topic.service} and {commands.topic.service}", file=sys.stderr, flush=True)

    pending = {}  # plan frame -> record, waiting for its command
    first_cmd = {}  # (plan frame, sensor time) -> control's first command about it
    done = 0
    last = time.monotonic()
    while done < a.plans and time.monotonic() - last < a.timeout:
        got = False
        # Wake on the plan's data event (5 ms at most: commands come at 20 Hz into a queue of
        # two); read the plans in place (zero copy) and give each sample back at once.
        m = plans.wait(0.005, copy=False)
        while m is not None:
            with m:
                pending[m.frame_id] = plan_record(m, contract)
            got = True
            m = plans.receive(copy=False)
        while (m := commands.receive()) is not None:
            c = command_record(m)
            first_cmd.setdefault((c["plan_frame_id"], c["sensor_time_ns"]), c)
        for frame in sorted(pending):
            p = pending[frame]
            c = first_cmd.get((frame, p["sensor_time_ns"]))
            if c is None:
                continue
            p["command"] = c
            del pending[frame]
            done += 1
            if a.json:
                print(json.dumps(p), flush=True)
            else:
                print(
                    f"frame {frame:>5}  {'valid' if p['valid'] else 'INVALID ' + ','.join(p['reasons'])}  "
                    f"path/cand {p['mode']:.0f}/{p['candidate']:.0f}  waypoint[0] "
                    f"({p['waypoints'][0][0]:+.2f}, {p['waypoints'][0][1]:+.2f})  "
                    f"steer {c['steer']:+.2f} thr {c['throttle']:.2f} brk {c['brake']:.2f} acc {c['accel']:+.2f}",
                    flush=True,
                )
            if done >= a.plans:
                break
        if got:
            last = time.monotonic()
    if done < a.plans:
        print(f"read {done} of {a.plans} plans with their commands before the {a.timeout} s timeout", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
