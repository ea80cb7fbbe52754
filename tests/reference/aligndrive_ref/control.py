"""Numpy reference of the official agent's controller with `control_2m5hz` (float64).

Our own formulation of `docs/selection-and-control.md` (official sources:
`leaderboard/team_code/pid_controller.py`, `leaderboard/pid/control_2m5hz.json`,
`aligndrive_b2d_agent.py run_step`). `official_state_bugs=True` reproduces the two defects
(turn window reset that only works once; stuck speed range never restored).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class ControlCfg:
    official_state_bugs: bool = True
    turn_kp: float = 3.0
    turn_ki: float = 0.0
    turn_kd: float = 0.0
    turn_kp_right: float = 1.8
    turn_ki_right: float = 0.2
    turn_kp_change_lane: float = 3.0
    turn_ki_change_lane: float = 0.2
    turn_n: int = 40
    speed_kp: float = 5.0
    speed_ki: float = 0.2
    speed_kd: float = 1.0
    speed_n: int = 40
    waypoint_rate: float = 5.0
    valid_waypoints: int = 6
    speed_pairs: tuple = (0, 1)
    speed_pairs_stuck: tuple = (0, 1, 2, 3, 4)
    aim_waypoint: int = 0
    aim_waypoint_change_lane: int = 4
    max_steer: float = 1.0
    max_throttle: float = 8.0
    clip_delta: float = 5.0
    brake_speed: float = 0.4
    brake_ratio: float = 1.1
    min_desired_speed: float = 0.0
    max_desired_speed: float = 10.0
    stuck_speed: float = 0.3
    stuck_frames: int = 150
    stuck_frames_light: int = 450
    creep_frames: int = 30
    creep_frames_light: int = 20


class Window:
    """The last n errors, initially zeros; `clear_once` models the aliasing defect."""

    def __init__(self, n: int, clear_once: bool):
        self.errors = [0.0] * n
        self.clear_once = clear_once
        self.cleared = False

    def push(self, e: float):
        self.errors = self.errors[1:] + [e]

    def clear(self):
        if self.clear_once and self.cleared:
            return
        self.cleared = True
        self.errors = [0.0] * len(self.errors)


def pid(window: Window, kp, ki, kd, e: float) -> float:
    window.push(e)
    w = np.asarray(window.errors, dtype=np.float64)
    return kp * e + ki * float(w.mean()) + kd * float(w[-1] - w[-2])


class Agent:
    def __init__(self, cfg: ControlCfg):
        self.cfg = cfg
        self.turn = Window(cfg.turn_n, cfg.official_state_bugs)
        self.speed = Window(cfg.speed_n, False)
        self.prev_angle = 0.0
        self.counter = 0
        self.creep = 0
        self.stuck_range = False

    def _creep(self, speed: float, light: int) -> bool:
        c = self.cfg
        red = light in (1, 2)
        limit = c.stuck_frames_light if red else c.stuck_frames
        length = c.creep_frames_light if red else c.creep_frames
        self.counter = self.counter + 1 if speed < c.stuck_speed else max(0, self.counter - 1)
        if self.creep > 0:
            if self.creep < length:
                self.creep += 1
                return True
            self.counter, self.creep = 0, 0
            return False
        if self.counter > limit:
            self.creep = 1
            return True
        return False

    def step(self, waypoints, fastest, speed: float, command: int, light: int) -> dict:
        c = self.cfg
        creeping = self._creep(speed, light)
        if creeping:
            self.stuck_range = True
        elif not c.official_state_bugs:
            self.stuck_range = False
        traj = np.asarray(fastest if creeping else waypoints, dtype=np.float64).reshape(-1, 2)
        w = traj[: c.valid_waypoints]
        if command == 1:
            kp, ki, aim_i = c.turn_kp_right, c.turn_ki_right, c.aim_waypoint
        elif command == 4:
            kp, ki, aim_i = c.turn_kp_change_lane, c.turn_ki_change_lane, c.aim_waypoint_change_lane
        else:
            kp, ki, aim_i = c.turn_kp, c.turn_ki, c.aim_waypoint
        pairs = c.speed_pairs_stuck if self.stuck_range else c.speed_pairs
        desired = sum(float(np.hypot(*(w[i + 1] - w[i]))) for i in pairs) * c.waypoint_rate / len(pairs)
        ax, ay = w[aim_i]
        angle = float(np.degrees(np.pi / 2 - np.arctan2(ay, ax)) / 90.0)
        if (abs(ax) < 0.01 and abs(ay) < 0.01) or ay < 0:
            angle = 0.0
        reset = angle * self.prev_angle < 0
        if reset:
            self.turn.clear()
        steer = float(np.clip(pid(self.turn, kp, ki, c.turn_kd, angle), -c.max_steer, c.max_steer))
        desired = min(max(desired, c.min_desired_speed), c.max_desired_speed)
        brake = desired < c.brake_speed or speed / desired > c.brake_ratio or speed >= c.max_desired_speed
        delta = float(np.clip(desired - speed, 0.0, c.clip_delta))
        throttle = float(np.clip(pid(self.speed, c.speed_kp, c.speed_ki, c.speed_kd, delta), 0.0, c.max_throttle))
        if brake:
            throttle = 0.0
        self.prev_angle = angle
        b = 1.0 if brake else 0.0
        if b < 0.05 or throttle > b:
            b = 0.0
        return {
            "steer": steer, "throttle": min(max(throttle, 0.0), 1.0), "brake": b,
            "throttle_pid": throttle, "desired_speed": desired, "angle": angle, "delta": delta,
            "is_stuck": float(creeping), "stuck_range": float(self.stuck_range),
            "window_reset": float(reset), "stuck_counter": float(self.counter),
            "creep_frame": float(self.creep),
        }


# ---------------------------------------------------------------- navigation (sensor side)

class Route:
    """Route points (x, y, road_option) consumed as the vehicle reaches them: each frame the
    farthest point within `radius` (looking at most `lookahead` metres of route ahead) and
    all before it are dropped, at least two points stay."""

    def __init__(self, nodes, radius: float, lookahead: float):
        self.nodes = [tuple(n) for n in nodes]
        self.radius, self.lookahead = radius, lookahead

    def step(self, pos):
        n = self.nodes
        if len(n) == 1:
            return n[0], n[0]
        travelled, reach, drop = 0.0, -np.inf, 0
        for i in range(1, len(n)):
            if travelled > self.lookahead:
                break
            travelled += float(np.hypot(n[i][0] - n[i - 1][0], n[i][1] - n[i - 1][1]))
            d = float(np.hypot(n[i][0] - pos[0], n[i][1] - pos[1]))
            if reach < d <= self.radius:
                reach, drop = d, i
        for _ in range(drop):
            if len(n) > 2:
                n.pop(0)
        return (n[1], n[2]) if len(n) > 2 else (n[1], n[1])


def ego_point(node, pos, compass: float):
    c = 0.0 if np.isnan(compass) else compass
    dx, dy = node[0] - pos[0], -(node[1] - pos[1])
    return np.array([np.cos(c) * dx - np.sin(c) * dy, np.sin(c) * dx + np.cos(c) * dy])


class Navigation:
    def __init__(self, nodes, history=30, lateral=1.5, min_gap=0.5):
        self.near, self.far = Route(nodes, 4.0, 50.0), Route(nodes, 7.5, 25.0)
        self.raw_history = []
        self.history, self.lateral, self.min_gap = history, lateral, min_gap

    def step(self, pos, compass):
        near, near_next = self.near.step(pos)
        far, _ = self.far.step(pos)
        if np.hypot(near[0] - far[0], near[1] - far[1]) < self.min_gap:
            far = near_next
        tp_near, tp_far = ego_point(near, pos, compass), ego_point(far, pos, compass)
        raw = 3 if near[2] < 0 else int(near[2]) - 1
        cmd = raw
        if cmd not in (4, 5):
            cmd = next((lc for lc in (4, 5) if lc in self.raw_history), cmd)
        x = tp_near[0]
        if cmd == 4 and x >= 0 or cmd == 5 and x <= 0:
            cmd = 3
        elif cmd == 2 and x <= -self.lateral:
            cmd = 4
        elif cmd == 2 and x >= self.lateral:
            cmd = 5
        self.raw_history = (self.raw_history + [int(near[2]) - 1])[-self.history:]
        return cmd, tp_near, tp_far
