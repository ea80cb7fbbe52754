"""Writes the selection + control parity fixtures: a seeded 16-frame drive.

    OMP_NUM_THREADS=1 python export_selection_control.py --out tests/fixtures/tiny [--seed 7] \
        [--agents 10]

`--agents 30` gives the SOTA size (the committed tiny fixtures use 10 to stay small); the Rust
test reads another directory from `ALIGNDRIVE_SC_FIXTURES`.

Phases (one continuous drive; the controller's creep state feeds the next frame's selection as
`is_stuck`, as in the official agent):
  f0-f3   moving, scattered agents and a crossing car: the fast candidates collide, a moving
          candidate is chosen; commands LANEFOLLOW, RIGHT, CHANGE_LANE_LEFT, LANEFOLLOW;
  f4-f6   red light, a car ahead (stopped, oncoming, overlapping): the stopping selection
          (boost, the best-rule and first-candidate fallbacks, the soft retry);
  f7-f12  standing still -> stuck counter -> creep (soft scores, no boost, the fastest passing
          candidate; f10 has a car on top of us: stuck + colliding now);
  f13-f15 moving again (the official stuck range stays, the fixed one returns).
The stuck/creep frame counts are shortened (`cfg.control.*` keys in the inputs) so the episode
fits in 16 frames. The controller runs twice: official defects on (`f{k}.control.*`) and fixed
(`f{k}.control_fixed.*`).

Near-ties (a rectangle distance within 1e-4 of 0, 0.3 or 0.05 m, a reference-score tie) would
make a flag depend on float rounding: such an agent set is re-drawn and the frame is named in
the log.

`--longitudinal LDIR --drive-path DDIR` (the chained graph, `parity.sh`): the first frames (one
per frame of those exports) take their selection inputs from the torch longitudinal export
(candidates, scores, agent corners / confidence / class, light state) and the drive-path export
(mode logits, 2 m paths, command, ego speed) instead of the synthetic scene, so the selection
and the controller run on the graph's own outputs; `--agents` is then the head's top-k. The
synthetic phases follow, so a moving and a stopping selection are always compared. A near-tie
in a chained frame cannot be re-drawn: it is named in the log.

Outputs: OUT/selection_control_inputs.safetensors, OUT/selection_control_expected.safetensors.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np
import torch
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from aligndrive_ref.control import Agent, ControlCfg, Navigation  # noqa: E402
from aligndrive_ref.selection import (  # noqa: E402
    SelectionCfg, box_corners, rect_signed_distance, select, speed_limited)

M, C, T, P, A = 6, 5, 15, 15, 10
SPEEDS = [0.25, 1.7, 4.0, 6.0, 8.5]
F32 = torch.float32
OVERRIDES = dict(stuck_frames=3, stuck_frames_light=5, creep_frames=4, creep_frames_light=3)

PHASE = (["move"] * 4) + (["red"] * 3) + (["stand"] * 6) + (["move"] * 3)
SPEED = [5.0, 5.5, 6.0, 5.8, 3.0, 1.0, 0.2, 0.0, 0.0, 0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
COMMAND = [3, 1, 4, 3, 3, 3, 2, 3, 3, 3, 3, 3, 3, 3, 0, 3]
LIGHT = [0, 3, 0, 0, 1, 1, 1, 3, 3, 0, 0, 0, 0, 0, 3, 0]


def paths(rng):
    """[M, P, 2] per-step 2 m paths with a curvature per mode; [M] heading function."""
    out = np.zeros((M, P, 2), np.float32)
    kappa = rng.uniform(-0.06, 0.06, M)
    kappa[0] = 0.0
    for m in range(M):
        for k in range(P):
            th = math.pi / 2 - kappa[m] * 2.0 * (k + 0.5)
            out[m, k] = 2.0 * math.cos(th), 2.0 * math.sin(th)
    return out, kappa


def candidates(rng, kappa, scale):
    out = np.zeros((M, C, T, 2), np.float32)
    for m in range(M):
        for c, v in enumerate(SPEEDS):
            s = 0.0
            for t in range(T):
                d = v * scale * 0.2 * (1 + 0.05 * rng.standard_normal())
                th = math.pi / 2 - kappa[m] * (s + d / 2)
                out[m, c, t] = d * math.cos(th), d * math.sin(th)
                s += d
    return out


def agent(x, y, yaw, v, yaw_rate=0.0, length=4.5, width=2.0):
    steps = [(0.0, 0.0)]
    h = yaw
    for _ in range(T):
        h += yaw_rate * 0.2
        steps.append((v * 0.2 * math.cos(h), v * 0.2 * math.sin(h)))
    st = torch.tensor(steps, dtype=F32)
    return box_corners(st, x, y, yaw, length / 2, width / 2, 0.1)


def agents(rng, k):
    """Per-frame agent set: [A, T+1, 4, 2] corners, confidence, class."""
    corners, conf, cls = [], [], []
    phase = PHASE[k]
    # scattered background traffic
    for _ in range(A - 3):
        x, y = rng.uniform(-14, 14), rng.uniform(-6, 45)
        if abs(x) < 3.5 and -4 < y < 25:
            x += 8.0 * np.sign(x if x != 0 else 1)
        corners.append(agent(x, y, rng.uniform(-math.pi, math.pi), rng.uniform(0, 7),
                             rng.uniform(-0.2, 0.2), rng.uniform(3.8, 5.2), rng.uniform(1.7, 2.2)))
        conf.append(rng.uniform(0.0, 1.0))
        cls.append(int(rng.choice([0, 0, 0, 1, 2, 3, 4, 5, 6, 9, 10, 11])))
    # scene-defining agents
    if phase == "move":
        # a car crossing from the right ~14-20 m ahead: the fastest candidates meet it
        y = rng.uniform(14, 20)
        corners.append(agent(rng.uniform(9, 12), y, math.pi + rng.uniform(-0.1, 0.1), rng.uniform(4, 6)))
        corners.append(agent(rng.uniform(-3, 3) + 6.0, rng.uniform(30, 40), -math.pi / 2, rng.uniform(0, 3)))
        corners.append(agent(-4.0, rng.uniform(-8, -5), math.pi / 2, rng.uniform(3, 5)))
    elif phase == "red":
        if k == 5:   # oncoming in our lane: every candidate meets it late -> best rule score
            corners.append(agent(0.0, 10.6, -math.pi / 2, 3.0))
        else:        # stopped ahead; at f6 overlapping our front: everything collides now
            lead = [9.0, 6.5, 4.25][k - 4]
            corners.append(agent(rng.uniform(-0.2, 0.2), lead, math.pi / 2 + rng.uniform(-0.05, 0.05), 0.0))
        corners.append(agent(-3.6, rng.uniform(2, 8), math.pi / 2, 0.0))
        corners.append(agent(rng.uniform(-1, 1), rng.uniform(25, 30), math.pi / 2, 0.0, length=0.4, width=0.4))
    else:  # standing still in a queue
        if k == 10:
            corners.append(agent(0.3, 3.0, math.pi / 2, 0.0))       # on top of us
        else:
            corners.append(agent(rng.uniform(-0.3, 0.3), rng.uniform(5.0, 5.6), math.pi / 2, 0.0))
        corners.append(agent(3.7, rng.uniform(-3, 3), math.pi / 2, rng.uniform(0, 1)))
        corners.append(agent(-3.7, rng.uniform(8, 14), -math.pi / 2, rng.uniform(2, 6)))
    conf += [0.9, 0.8, 0.7 if phase != "red" else 0.9]
    cls += [0, 0, 7 if phase == "red" else 0]   # in "red" the small box is a traffic light
    return torch.stack(corners), torch.tensor(conf, dtype=F32), torch.tensor(cls, dtype=F32)


def near_ties(inp, cfg, is_stuck):
    """Names of the quantities of this frame within 1e-4 of a decision boundary."""
    mode = int(torch.argmax(inp["mode_logits"]))
    ties = []
    ref = inp["scores"][mode]
    if torch.unique(ref).numel() != ref.numel():
        ties.append("reference tie")
    steps = torch.cat([torch.zeros(C, 1, 2), inp["candidates"][mode]], 1)
    lim = speed_limited(steps, float(inp["ego_speed"]), cfg)
    ego = box_corners(lim, 0.0, 0.0, cfg.ego_start_heading, cfg.ego_half_length, cfg.ego_half_width,
                      cfg.heading_hold_distance)
    _, d = rect_signed_distance(ego[:, None], inp["agent_corners"][None])
    ok = (inp["agent_confidence"] >= 0.3)[None, :, None].expand_as(d)
    for thr, name in [(0.0, "overlap"), (cfg.hard_gap, "hard gap"), (cfg.soft_gap, "soft gap")]:
        if ((d - thr).abs() < 1e-4)[ok].any():
            ties.append(name)
    return ties


def route_drive(rng, frames):
    """A route (planner frame, metres; RoadOption per node) and the ego's pose per frame:
    sparse STRAIGHT nodes with the ego 2 m right then left of them (refine to lane changes,
    collapsed far points -> force_two_tp), lane following, a RIGHT turn, a VOID node, a lane
    change left (then extended)."""
    nodes, opts = [(0.0, 0.0)], [3]
    def add(dx, dy, opt):
        x, y = nodes[-1]
        nodes.append((x + dx, y + dy))
        opts.append(opt)
    for _ in range(5):
        add(0.0, -10.0, 3)
    for _ in range(4):
        add(0.0, -3.0, 4)
    for i in range(5):
        a = 0.3 * (i + 1)
        add(3.0 * math.sin(a), -3.0 * math.cos(a), 2)
    add(3.0, -1.0, -1)
    for i in range(3):
        add(3.0, 1.2, 5)
    for _ in range(8):
        add(3.0, 0.0, 4)
    pts = np.array(nodes)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    poses = []
    for k in range(frames):
        s = 7.0 * k
        i = min(int(np.searchsorted(arc, s, side="right")) - 1, len(seg) - 1)
        t = (s - arc[i]) / seg[i]
        p = pts[i] + t * (pts[i + 1] - pts[i])
        d = (pts[i + 1] - pts[i]) / seg[i]
        right = np.array([-d[1], d[0]])   # the ego's right in the planner frame
        # 2 m left of the STRAIGHT nodes (they are on our right: refined to CHANGE_LANE_RIGHT),
        # then 2 m right of them (CHANGE_LANE_LEFT), then near the route
        offset = -2.0 if k < 2 else (2.0 if k < 5 else rng.uniform(-0.3, 0.3))
        p = p + offset * right
        compass = math.pi / 2 - math.atan2(-d[1], d[0]) + rng.uniform(-0.03, 0.03)
        poses.append((p.astype(np.float32), np.float32(compass)))
    route = np.array([[x, y, o] for (x, y), o in zip(nodes, opts)], np.float32)
    return route, poses


def chained_frames(ldir: str, ddir: str) -> list[dict[str, torch.Tensor]]:
    """The selection inputs of every frame of the longitudinal and drive-path exports."""
    from safetensors.torch import load_file
    lo = load_file(os.path.join(ldir, "longitudinal_expected.safetensors"))
    di = load_file(os.path.join(ddir, "drive_path_inputs.safetensors"))
    do = load_file(os.path.join(ddir, "drive_path_expected.safetensors"))
    frames = []
    while f"f{len(frames)}.long.candidates" in lo:
        p = f"f{len(frames)}."
        cand = lo[p + "long.candidates"]
        if tuple(cand.shape[:3]) != (M, C, T):
            raise SystemExit(f"{ldir}: candidates {tuple(cand.shape)}, selection needs [{M},{C},{T},2]")
        frames.append({
            "mode_logits": do[p + "path.logits"].float(), "candidates": cand.float(),
            "scores": lo[p + "long.scores"].float(), "drive_paths": do[p + "path.step"].float(),
            "agent_corners": lo[p + "long.agent_corners"].float(),
            "agent_confidence": lo[p + "long.agent_confidence"].float(),
            "agent_class": lo[p + "long.agent_class"].float(),
            "light_state": lo[p + "long.light_state"].float(),
            "ego_speed": di[p + "ego.speed"].float(), "command": di[p + "nav.command"].float(),
        })
    if not frames:
        raise SystemExit(f"{ldir}: no longitudinal frames")
    return frames


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--agents", type=int, default=10, help="agents per frame (SOTA: 30)")
    ap.add_argument("--longitudinal", metavar="LDIR", help="longitudinal export feeding the first frames")
    ap.add_argument("--drive-path", metavar="DDIR", help="drive-path export feeding the first frames")
    args = ap.parse_args()
    global A
    chained = []
    if bool(args.longitudinal) != bool(args.drive_path):
        raise SystemExit("--longitudinal and --drive-path go together (the chained graph)")
    if args.longitudinal:
        chained = chained_frames(args.longitudinal, args.drive_path)
        args.agents = int(chained[0]["agent_confidence"].numel())
    if args.agents < 4:
        raise SystemExit("--agents must be at least 4 (three scene agents + background)")
    A = args.agents
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    scfg = SelectionCfg()
    official = Agent(ControlCfg(official_state_bugs=True, **OVERRIDES))
    fixed = Agent(ControlCfg(official_state_bugs=False, **OVERRIDES))
    inputs, expected = {}, {}
    is_stuck = False
    moving = stopping = 0
    for k in range(len(PHASE)):
        drive, kappa = paths(rng)
        logits = torch.tensor(rng.standard_normal(M), dtype=F32)
        scale = 0.35 if PHASE[k] != "move" else 1.0
        cands = torch.tensor(candidates(rng, kappa, scale))
        scores = torch.tensor(rng.standard_normal((M, C)), dtype=F32)
        if PHASE[k] == "move":
            scores[:, 3:] += 1.0     # the network likes going fast
        for attempt in range(20):
            if k < len(chained):
                inp = chained[k]
                ties = near_ties(inp, scfg, is_stuck)
                if ties:
                    print(f"f{k} (chained): near-tie ({', '.join(ties)}): kept, compared as is")
                break
            corners, conf, cls = agents(rng, k)
            inp = {
                "mode_logits": logits, "candidates": cands, "scores": scores,
                "drive_paths": torch.tensor(drive), "agent_corners": corners,
                "agent_confidence": conf, "agent_class": cls,
                "light_state": torch.tensor([float(LIGHT[k])]),
                "ego_speed": torch.tensor([SPEED[k]], dtype=F32),
                "command": torch.tensor([float(COMMAND[k])]),
            }
            ties = near_ties(inp, scfg, is_stuck)
            if not ties:
                break
            print(f"f{k}: near-tie ({', '.join(ties)}), agents re-drawn (attempt {attempt + 1})")
        else:
            raise SystemExit(f"f{k}: could not avoid near-ties")
        if k < len(chained):
            SPEED[k], COMMAND[k], LIGHT[k] = (float(inp["ego_speed"][0]), int(inp["command"][0]),
                                              int(inp["light_state"][0]))
        out = select(inp, scfg, is_stuck)
        inputs.update({f"f{k}.{n}": v.clone().contiguous() for n, v in inp.items()})
        expected.update({f"f{k}.select.{n}": v.clone().contiguous() for n, v in out.items()})
        wp = out["waypoints"].numpy().astype(np.float32)
        fw = out["fastest_waypoints"].numpy().astype(np.float32)
        # the controller sees the float32 trajectories as the official agent does
        for agent_, pre in [(official, "control"), (fixed, "control_fixed")]:
            o = agent_.step(wp, fw, float(np.float32(SPEED[k])), COMMAND[k], LIGHT[k])
            expected.update({f"f{k}.{pre}.{n}": torch.tensor([v], dtype=torch.float64).to(F32)
                             for n, v in o.items()})
        is_stuck = bool(expected[f"f{k}.control.is_stuck"][0] > 0.5)
        cand = int(out["candidate"][0])
        travel = float(out["waypoints"][-1].norm())
        moving += travel > 5.0
        stopping += travel < 2.0
        print(f"f{k} {PHASE[k]:5s} mode {int(out['mode'][0])} cand {cand} rule "
              f"{out['rule_used'].tolist()} fallback {int(out['fallback'][0])} retry "
              f"{int(out['soft_retry'][0])} boost {int(out['red_light_boost'][0])} "
              f"stuck_in {int(out['is_stuck'][0])} travel {travel:.1f} m | steer "
              f"{expected[f'f{k}.control.steer'][0]:.3f} thr {expected[f'f{k}.control.throttle'][0]:.2f}"
              f" brake {expected[f'f{k}.control.brake'][0]:.0f} creep "
              f"{expected[f'f{k}.control.creep_frame'][0]:.0f}")
    if not (moving and stopping):
        raise SystemExit(f"the drive must contain moving and stopping selections ({moving}, {stopping})")
    route, poses = route_drive(rng, len(PHASE))
    nav = Navigation([(float(x), float(y), int(o)) for x, y, o in route])
    inputs["nav.route"] = torch.tensor(route)
    commands = []
    for k, (pos, compass) in enumerate(poses):
        cmd, tp_near, tp_far = nav.step((float(pos[0]), float(pos[1])), float(compass))
        commands.append((cmd, round(float(np.hypot(*(tp_far - tp_near))), 1)))
        inputs[f"f{k}.nav.pos"] = torch.tensor(pos)
        inputs[f"f{k}.nav.compass"] = torch.tensor([compass])
        expected[f"f{k}.nav.command"] = torch.tensor([float(cmd)])
        expected[f"f{k}.nav.tp_near"] = torch.tensor(tp_near, dtype=torch.float64).to(F32)
        expected[f"f{k}.nav.tp_far"] = torch.tensor(tp_far, dtype=torch.float64).to(F32)
    print("navigation (command, |tp_far - tp_near|)", commands)
    inputs["frames"] = torch.tensor([float(len(PHASE))])
    inputs["dims"] = torch.tensor([M, C, T, P, A], dtype=F32)
    for n, v in OVERRIDES.items():
        inputs[f"cfg.control.{n}"] = torch.tensor([float(v)])
    os.makedirs(args.out, exist_ok=True)
    save_file(inputs, os.path.join(args.out, "selection_control_inputs.safetensors"))
    save_file(expected, os.path.join(args.out, "selection_control_expected.safetensors"))
    print(f"{len(inputs)} input and {len(expected)} expected tensors -> {args.out}")


if __name__ == "__main__":
    main()
