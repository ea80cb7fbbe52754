//! The sensor side's navigation (pure functions and two small route planners), as the official
//! agent: `official:leaderboard/team_code/planner.py RoutePlanner.run_step`,
//! `official:leaderboard/team_code/aligndrive_b2d_agent.py AlignDriveAgent.tick`
//! (`force_two_tp`), `run_step` (ego-frame target points, RoadOption → command),
//! `extend_cmd`, `refine_cmd`.
//!
//! Commands (the model's `nav.command`, codebook row): 0 LEFT, 1 RIGHT, 2 STRAIGHT,
//! 3 LANEFOLLOW, 4 CHANGE_LANE_LEFT, 5 CHANGE_LANE_RIGHT (CARLA `RoadOption` − 1, VOID →
//! LANEFOLLOW). Target points are in the lidar/ego frame (x right, y forward, metres).

use std::collections::VecDeque;

use aligndrive_config::ControlConfig;
use nalgebra::Vector2;

use crate::selection::geometry::rotate;

/// Command CHANGE_LANE_LEFT.
pub const CHANGE_LANE_LEFT: u8 = 4;
/// Command CHANGE_LANE_RIGHT.
pub const CHANGE_LANE_RIGHT: u8 = 5;
/// Command RIGHT.
pub const RIGHT: u8 = 1;
/// Command STRAIGHT.
pub const STRAIGHT: u8 = 2;
/// Command LANEFOLLOW.
pub const LANE_FOLLOW: u8 = 3;

/// Bad navigation input.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum NavigationError {
    /// Not a CARLA RoadOption value.
    #[error("road option {0} is not a CARLA RoadOption (-1 VOID, 1..=6 LEFT..CHANGELANERIGHT)")]
    RoadOption(i32),
    /// The route is empty.
    #[error("the route has no points; give the route planner at least one node")]
    EmptyRoute,
    /// A position is NaN or infinite.
    #[error("navigation input `{0}` is not finite")]
    NonFinite(&'static str),
    /// The `[control]` navigation keys break a rule.
    #[error("[control] is invalid: {0}")]
    Config(String),
}

/// CARLA `RoadOption` (its integer value) → command 0..=5 (`VOID` → LANEFOLLOW).
pub fn command_from_road_option(raw: i32) -> Result<u8, NavigationError> {
    match raw {
        -1 => Ok(LANE_FOLLOW),
        1..=6 => Ok((raw - 1) as u8),
        _ => Err(NavigationError::RoadOption(raw)),
    }
}

/// Official `extend_cmd`: a lane change stays a lane change; another command becomes
/// CHANGE_LANE_LEFT (checked first) or CHANGE_LANE_RIGHT while one is among `history` (the
/// previous frames' raw commands).
pub fn extend_cmd(command: u8, history: impl Iterator<Item = u8> + Clone) -> u8 {
    if command == CHANGE_LANE_LEFT || command == CHANGE_LANE_RIGHT {
        return command;
    }
    for focus in [CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT] {
        if history.clone().any(|c| c == focus) {
            return focus;
        }
    }
    command
}

/// Official `refine_cmd` on the near target point's lateral offset `x`: a lane change towards
/// the side the target is not on becomes LANEFOLLOW (left with x ≥ 0, right with x ≤ 0);
/// STRAIGHT with x ≤ −`lateral` / ≥ `lateral` becomes a lane change left / right.
pub fn refine_cmd(command: u8, tp_near_x: f64, lateral: f64) -> u8 {
    match command {
        CHANGE_LANE_LEFT if tp_near_x >= 0.0 => LANE_FOLLOW,
        CHANGE_LANE_RIGHT if tp_near_x <= 0.0 => LANE_FOLLOW,
        STRAIGHT if tp_near_x <= -lateral => CHANGE_LANE_LEFT,
        STRAIGHT if tp_near_x >= lateral => CHANGE_LANE_RIGHT,
        c => c,
    }
}

/// A route point in the planner's (GPS-derived, metres) frame with its CARLA RoadOption.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RouteNode {
    /// Position (m).
    pub position: [f64; 2],
    /// CARLA RoadOption value (-1, 1..=6).
    pub road_option: i32,
}

/// The point `node` in the ego frame of a vehicle at `pos` with compass `compass` (rad),
/// as the official agent: `R(compass) · (node.x − pos.x, −(node.y − pos.y))`; a NaN compass
/// counts as 0 (the official agent's rule for the IMU's NaN frames).
pub fn to_ego_frame(node: [f64; 2], pos: [f64; 2], compass: f64) -> [f64; 2] {
    let compass = if compass.is_nan() { 0.0 } else { compass };
    let d = Vector2::new(node[0] - pos[0], -(node[1] - pos[1]));
    let v = rotate(d, compass);
    [v.x, v.y]
}

/// Official `force_two_tp`: when the far target point collapsed onto the near one (closer
/// than `min_gap`), the near planner's next point replaces it.
pub fn force_two_tp(
    near: RouteNode,
    near_next: RouteNode,
    far: RouteNode,
    min_gap: f64,
) -> RouteNode {
    let d = Vector2::new(
        near.position[0] - far.position[0],
        near.position[1] - far.position[1],
    );
    if d.norm() < min_gap { near_next } else { far }
}

/// The official `RoutePlanner`: pops the route points within `min_distance` (looking at most
/// `max_distance` of route ahead), keeping at least two.
#[derive(Debug, Clone)]
pub struct RoutePlanner {
    route: VecDeque<RouteNode>,
    min_distance: f64,
    max_distance: f64,
}

impl RoutePlanner {
    /// A planner over `route` (at least one node).
    pub fn new(
        route: impl IntoIterator<Item = RouteNode>,
        min_distance: f64,
        max_distance: f64,
    ) -> Result<Self, NavigationError> {
        let route: VecDeque<RouteNode> = route.into_iter().collect();
        if route.is_empty() {
            return Err(NavigationError::EmptyRoute);
        }
        if route
            .iter()
            .any(|n| !(n.position[0].is_finite() && n.position[1].is_finite()))
        {
            return Err(NavigationError::NonFinite("route position"));
        }
        Ok(Self {
            route,
            min_distance,
            max_distance,
        })
    }

    /// One frame at position `pos`: the next route point and the one after it (the same point
    /// twice when only two remain; the only point twice for a one-point route, where the
    /// official code would fail).
    pub fn run_step(&mut self, pos: [f64; 2]) -> (RouteNode, RouteNode) {
        if self.route.len() == 1 {
            return (self.route[0], self.route[0]);
        }
        let dist = |a: [f64; 2], b: [f64; 2]| Vector2::new(a[0] - b[0], a[1] - b[1]).norm();
        let mut to_pop = 0;
        let mut farthest = f64::NEG_INFINITY;
        let mut cumulative = 0.0;
        for i in 1..self.route.len() {
            if cumulative > self.max_distance {
                break;
            }
            cumulative += dist(self.route[i].position, self.route[i - 1].position);
            let d = dist(self.route[i].position, pos);
            if d <= self.min_distance && d > farthest {
                farthest = d;
                to_pop = i;
            }
        }
        for _ in 0..to_pop {
            if self.route.len() > 2 {
                self.route.pop_front();
            }
        }
        if self.route.len() > 2 {
            (self.route[1], self.route[2])
        } else {
            (self.route[1], self.route[1])
        }
    }
}

/// What the sensor hands the model per frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavigationFrame {
    /// Command 0..=5 after extension and refinement (`nav.command`).
    pub command: u8,
    /// Near target point, ego frame (`nav.tp_near`).
    pub tp_near: [f64; 2],
    /// Far target point, ego frame (`nav.tp_far`).
    pub tp_far: [f64; 2],
}

/// The agent's navigation: near (4 m, 50 m) and far (7.5 m, 25 m) planners over one route,
/// `force_two_tp`, the ego-frame target points and the command with `extend_cmd` (over the
/// last `command_history` raw commands) and `refine_cmd`.
#[derive(Debug, Clone)]
pub struct Navigator {
    near: RoutePlanner,
    far: RoutePlanner,
    history: VecDeque<u8>,
    cfg: ControlConfig,
}

impl Navigator {
    /// A navigator over `route` with the `[control]` navigation rules.
    pub fn new(route: &[RouteNode], cfg: &ControlConfig) -> Result<Self, NavigationError> {
        if let Some((key, msg)) = cfg.problems().into_iter().next() {
            return Err(NavigationError::Config(format!("{key}: {msg}")));
        }
        if let Some(n) = route
            .iter()
            .find(|n| command_from_road_option(n.road_option).is_err())
        {
            return Err(NavigationError::RoadOption(n.road_option));
        }
        Ok(Self {
            near: RoutePlanner::new(route.iter().copied(), cfg.route_near[0], cfg.route_near[1])?,
            far: RoutePlanner::new(route.iter().copied(), cfg.route_far[0], cfg.route_far[1])?,
            history: VecDeque::with_capacity(cfg.command_history + 1),
            cfg: cfg.clone(),
        })
    }

    /// One frame at planner position `pos` with compass `compass` (rad).
    pub fn step(
        &mut self,
        pos: [f64; 2],
        compass: f64,
    ) -> Result<NavigationFrame, NavigationError> {
        if !(pos[0].is_finite() && pos[1].is_finite()) {
            return Err(NavigationError::NonFinite("position"));
        }
        // NaN is the IMU's known glitch (treated as 0 like the official agent); ±inf is not.
        if compass.is_infinite() {
            return Err(NavigationError::NonFinite("compass"));
        }
        let (near, near_next) = self.near.run_step(pos);
        let (mut far, _) = self.far.run_step(pos);
        if self.cfg.force_two_tp {
            far = force_two_tp(near, near_next, far, self.cfg.two_tp_min_gap);
        }
        let tp_near = to_ego_frame(near.position, pos, compass);
        let tp_far = to_ego_frame(far.position, pos, compass);
        let raw = command_from_road_option(near.road_option)?;
        let mut command = raw;
        if self.cfg.extend_cmd {
            command = extend_cmd(command, self.history.iter().copied());
        }
        if self.cfg.refine_cmd {
            command = refine_cmd(command, tp_near[0], self.cfg.refine_lateral);
        }
        // The official history stores `RoadOption.value - 1` (VOID as -2, never a lane change).
        self.history
            .push_back(if near.road_option < 0 { u8::MAX } else { raw });
        if self.history.len() > self.cfg.command_history {
            self.history.pop_front();
        }
        Ok(NavigationFrame {
            command,
            tp_near,
            tp_far,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn road_options_map_to_commands() {
        assert_eq!(command_from_road_option(-1), Ok(LANE_FOLLOW));
        assert_eq!(command_from_road_option(1), Ok(0));
        assert_eq!(command_from_road_option(6), Ok(CHANGE_LANE_RIGHT));
        assert!(command_from_road_option(0).is_err());
        assert!(command_from_road_option(7).is_err());
    }

    #[test]
    fn extend_keeps_a_recent_lane_change_left_first() {
        let h = [3u8, 5, 3, 4];
        assert_eq!(extend_cmd(3, h.iter().copied()), CHANGE_LANE_LEFT);
        assert_eq!(extend_cmd(0, [3u8, 5].iter().copied()), CHANGE_LANE_RIGHT);
        assert_eq!(extend_cmd(5, h.iter().copied()), 5);
        assert_eq!(extend_cmd(2, [3u8].iter().copied()), 2);
    }

    #[test]
    fn refine_fixes_commands_against_the_target_side() {
        assert_eq!(refine_cmd(CHANGE_LANE_LEFT, 0.0, 1.5), LANE_FOLLOW);
        assert_eq!(refine_cmd(CHANGE_LANE_LEFT, -2.0, 1.5), CHANGE_LANE_LEFT);
        assert_eq!(refine_cmd(CHANGE_LANE_RIGHT, 0.0, 1.5), LANE_FOLLOW);
        assert_eq!(refine_cmd(STRAIGHT, -1.5, 1.5), CHANGE_LANE_LEFT);
        assert_eq!(refine_cmd(STRAIGHT, 1.6, 1.5), CHANGE_LANE_RIGHT);
        assert_eq!(refine_cmd(STRAIGHT, 1.0, 1.5), STRAIGHT);
        assert_eq!(refine_cmd(RIGHT, 9.0, 1.5), RIGHT);
    }

    #[test]
    fn ego_frame_flips_y_and_rotates_by_the_compass() {
        let p = to_ego_frame([10.0, 5.0], [10.0, 0.0], 0.0);
        assert!((p[0]).abs() < 1e-12 && (p[1] + 5.0).abs() < 1e-12);
        let q = to_ego_frame([11.0, 0.0], [10.0, 0.0], std::f64::consts::FRAC_PI_2);
        assert!(q[0].abs() < 1e-12 && (q[1] - 1.0).abs() < 1e-12, "{q:?}");
        assert_eq!(to_ego_frame([1.0, 2.0], [0.0, 0.0], f64::NAN), [1.0, -2.0]);
    }

    fn node(x: f64, y: f64, road_option: i32) -> RouteNode {
        RouteNode {
            position: [x, y],
            road_option,
        }
    }

    #[test]
    fn route_planner_pops_reached_points_and_keeps_two() {
        let route = (0..6).map(|i| node(0.0, 3.0 * i as f64, 4));
        let mut rp = RoutePlanner::new(route, 4.0, 50.0).unwrap();
        // at y = 3.5: points 0 (3.5 m), 1 (0.5 m), 2 (2.5 m) are within 4 m; farthest in
        // range is point 2 at 2.5 m? no: point 0 is not looked at (i starts at 1); the farthest
        // within range among 1, 2 is point 2 (2.5 m) → pop 2 → next = old point 3.
        let (a, b) = rp.run_step([0.0, 3.5]);
        assert_eq!((a.position[1], b.position[1]), (9.0, 12.0));
        let (a, b) = rp.run_step([0.0, 100.0]);
        assert_eq!(
            (a.position[1], b.position[1]),
            (9.0, 12.0),
            "nothing in range"
        );
        let (a, b) = rp.run_step([0.0, 14.0]);
        assert_eq!(
            (a.position[1], b.position[1]),
            (15.0, 15.0),
            "two left: the last twice"
        );
        assert!(RoutePlanner::new([], 4.0, 50.0).is_err());
    }

    #[test]
    fn force_two_tp_replaces_a_collapsed_far_point() {
        let (n, nn) = (node(0.0, 5.0, 4), node(0.0, 9.0, 4));
        assert_eq!(force_two_tp(n, nn, node(0.0, 5.3, 4), 0.5), nn);
        let far = node(0.0, 8.0, 4);
        assert_eq!(force_two_tp(n, nn, far, 0.5), far);
    }

    #[test]
    fn navigator_extends_then_refines_over_the_history() {
        let cfg = ControlConfig {
            command_history: 2,
            ..ControlConfig::default()
        };
        // a lane change left (RoadOption 5) 5 m ahead, then lane follow.
        let route = [
            node(0.0, 0.0, 4),
            node(0.0, -5.0, 5),
            node(0.0, -50.0, 4),
            node(0.0, -100.0, 4),
        ];
        let mut nav = Navigator::new(&route, &cfg).unwrap();
        // ego at the origin facing north (planner y is flipped into the ego frame's +y).
        let f = nav.step([0.0, 0.0], 0.0).unwrap();
        assert!((f.tp_near[1] - 5.0).abs() < 1e-9);
        // raw 4 (CHANGE_LANE_LEFT) but the target is not to the left (x = 0) → LANEFOLLOW.
        assert_eq!(f.command, LANE_FOLLOW);
        let f = nav.step([-2.0, -4.9], 0.0).unwrap();
        // passed the lane-change node: raw LANEFOLLOW, extended (history has 4), target to
        // the right of us now (x = +2): refined to LANEFOLLOW again.
        assert_eq!(f.command, LANE_FOLLOW);
        let f = nav.step([2.0, -4.9], 0.0).unwrap();
        // target on our left (x = -2): the extended lane change stands.
        assert_eq!(f.command, CHANGE_LANE_LEFT);
        for _ in 0..2 {
            nav.step([2.0, -4.9], 0.0).unwrap();
        }
        let f = nav.step([2.0, -4.9], 0.0).unwrap();
        assert_eq!(
            f.command, LANE_FOLLOW,
            "the lane change left the 2-frame history"
        );
    }
}
