//! Algorithm 1, Planning-Oriented Agent Insertion: pick a role, a start, a waypoint on the
//! ground-truth drive path and an arrival time; the agent then drives a straight line at
//! constant velocity through the waypoint, and takes the slot of the lowest-confidence agent.

use rand::{Rng, RngExt};

use crate::config::AugmentConfig;
use crate::frame::{Agent, GtFrame};
use crate::geometry::{
    AgentBox, Plane, Vec2, constant_velocity, cumulative, point_at, polyline_length,
};

/// What the inserted agent is meant to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Starts near the ego and reaches the path about when the ego does: may force a relabel.
    Threatening,
    /// Approaches slowly from afar; never comes within d_safe, so labels stay unchanged.
    NonThreatening,
}

impl Role {
    /// Code stored in `aug_role`: 1 threatening, 2 non-threatening (0 means no insertion).
    pub fn code(self) -> u8 {
        match self {
            Role::Threatening => 1,
            Role::NonThreatening => 2,
        }
    }
}

/// Where the inserted agent starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StartKind {
    /// Beside the waypoint, `near_range_m` away from it.
    Near,
    /// Anywhere `far_range_m` away from the ego.
    Far,
}

/// The sampled parameters of one inserted agent (Algorithm 1, lines 14-22).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InsertionPlan {
    /// Role.
    pub role: Role,
    /// Start kind.
    pub start_kind: StartKind,
    /// p_start: position at t = 0.
    pub start: Vec2,
    /// w: the waypoint on the drive path.
    pub waypoint: Vec2,
    /// Arc length of `waypoint` along the drive path (m).
    pub waypoint_arc_m: f32,
    /// t_arrival: time at which the agent passes `waypoint` (s).
    pub arrival_s: f32,
    /// Box width (m).
    pub width: f32,
    /// Box length (m).
    pub length: f32,
}

/// An inserted agent with its generated trajectory (Algorithm 1, line 23).
#[derive(Debug, Clone, PartialEq)]
pub struct InsertedAgent {
    /// The sampled parameters.
    pub plan: InsertionPlan,
    /// Constant velocity (m/s): (waypoint - start) / arrival.
    pub velocity: Vec2,
    /// Heading along the velocity (rad from +x).
    pub yaw: f32,
    /// Centre positions at t = 0..=T.
    pub motion: Vec<Vec2>,
}

impl InsertedAgent {
    /// GenerateTrajectory(p_start, w, t_arrival) over `steps` steps of `step_s`.
    pub fn from_plan(plan: InsertionPlan, steps: usize, step_s: f32) -> Self {
        let (velocity, motion) =
            generate_trajectory(plan.start, plan.waypoint, plan.arrival_s, steps, step_s);
        let heading = if velocity.norm() > 1e-3 {
            velocity
        } else {
            plan.waypoint - plan.start
        };
        let yaw = if heading.norm() > 1e-6 {
            heading.y.atan2(heading.x)
        } else {
            std::f32::consts::FRAC_PI_2
        };
        Self {
            plan,
            velocity,
            yaw,
            motion,
        }
    }

    /// Speed (m/s).
    pub fn speed(&self) -> f32 {
        self.velocity.norm()
    }

    /// The box at step `t` (clamped to the last step).
    pub fn box_at(&self, t: usize) -> AgentBox {
        let c = self.motion[t.min(self.motion.len().saturating_sub(1))];
        AgentBox {
            center: c,
            width: self.plan.width,
            length: self.plan.length,
            yaw: self.yaw,
        }
    }

    /// As a frame agent at t = 0 with the given confidence.
    pub fn as_agent(&self, confidence: f32) -> Agent {
        Agent {
            bbox: self.box_at(0),
            velocity: self.velocity,
            confidence,
            valid: true,
        }
    }
}

/// Straight-line, constant-velocity motion that passes `waypoint` at `arrival_s` and keeps
/// going afterwards. Returns the velocity and the positions at t = 0..=steps.
pub fn generate_trajectory(
    start: Vec2,
    waypoint: Vec2,
    arrival_s: f32,
    steps: usize,
    step_s: f32,
) -> (Vec2, Vec<Vec2>) {
    let velocity = (waypoint - start) * (1.0 / arrival_s.max(1e-3));
    (velocity, constant_velocity(start, velocity, steps, step_s))
}

/// SelectAgentRole: threatening with probability `threat_probability`.
pub fn select_role(rng: &mut impl Rng, cfg: &AugmentConfig) -> Role {
    if rng.random_bool(f64::from(cfg.threat_probability)) {
        Role::Threatening
    } else {
        Role::NonThreatening
    }
}

/// SampleNearPosition: a point `r ∈ near_range_m` from the waypoint at arc `arc_m`, to its left
/// or right, shifted along the path by up to ±r/2 (so it crosses the path at an angle).
pub fn sample_near_position(
    rng: &mut impl Rng,
    cfg: &AugmentConfig,
    path: &[Vec2],
    arc_m: f32,
) -> Vec2 {
    let (w, tangent) = point_at(path, arc_m);
    let r = rng.random_range(cfg.near_range_m[0]..=cfg.near_range_m[1]);
    let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    let along = rng.random_range(-0.5..=0.5f32) * r;
    w + tangent.left_normal() * (side * r) + tangent * along
}

/// SampleFarPosition: a point `r ∈ far_range_m` from `origin` (the ego) in any direction.
pub fn sample_far_position(rng: &mut impl Rng, cfg: &AugmentConfig, origin: Vec2) -> Vec2 {
    let r = rng.random_range(cfg.far_range_m[0]..=cfg.far_range_m[1]);
    let theta = rng.random_range(0.0..std::f32::consts::TAU);
    origin + Vec2::from_angle(theta) * r
}

/// SampleArrivalTime. Threatening: the ego's own arrival at the waypoint (`ego_step` steps)
/// ± `threat_arrival_jitter_s`, at least one step. Non-threatening: `far_arrival_range_s`.
pub fn sample_arrival_time(
    rng: &mut impl Rng,
    cfg: &AugmentConfig,
    role: Role,
    ego_step: usize,
) -> f32 {
    match role {
        Role::Threatening => {
            let j = cfg.threat_arrival_jitter_s;
            let jitter = if j > 0.0 {
                rng.random_range(-j..=j)
            } else {
                0.0
            };
            (ego_step as f32 * cfg.step_s + jitter).max(cfg.step_s)
        }
        Role::NonThreatening => {
            rng.random_range(cfg.far_arrival_range_s[0]..=cfg.far_arrival_range_s[1])
        }
    }
}

/// Samples all parameters of one insertion for `frame` (Algorithm 1, lines 15-22).
///
/// SelectWaypoint: a threatening agent aims at the ego's position after `k` steps, `k` drawn
/// from `threat_step_range`; a non-threatening one at a uniform arc length on the drive path.
pub fn sample_plan(
    rng: &mut impl Rng,
    cfg: &AugmentConfig,
    frame: &GtFrame,
    role: Role,
) -> InsertionPlan {
    let path = frame.path();
    let cum = cumulative(&frame.ego_disp);
    let steps = frame.steps();
    let (start_kind, arc, k) = match role {
        Role::Threatening => {
            let hi = cfg.threat_step_range[1].min(steps);
            let lo = cfg.threat_step_range[0].min(hi);
            let k = rng.random_range(lo..=hi);
            (StartKind::Near, cum[k], k)
        }
        Role::NonThreatening => {
            let len = polyline_length(&path).max(cum[steps]);
            (StartKind::Far, rng.random_range(0.0..=len), 0)
        }
    };
    let start = match start_kind {
        StartKind::Near => sample_near_position(rng, cfg, &path, arc),
        StartKind::Far => sample_far_position(rng, cfg, frame.ego_traj[0]),
    };
    let arrival_s = sample_arrival_time(rng, cfg, role, k);
    let width = rng.random_range(cfg.agent_width_m[0]..=cfg.agent_width_m[1]);
    let length = rng.random_range(cfg.agent_length_m[0]..=cfg.agent_length_m[1]);
    InsertionPlan {
        role,
        start_kind,
        start,
        waypoint: point_at(&path, arc).0,
        waypoint_arc_m: arc,
        arrival_s,
        width,
        length,
    }
}

/// The slot the inserted agent takes: a padding slot if any (nothing is removed), else the
/// valid agent of lowest confidence; ties go to the lowest index. `None` for zero slots.
pub fn lowest_confidence_slot(agents: &[Agent]) -> Option<usize> {
    lowest_confidence_index(agents.iter().map(|a| (a.valid, a.confidence)))
}

/// [`lowest_confidence_slot`] over `(valid, confidence)` pairs, for any agent representation.
pub fn lowest_confidence_index(slots: impl IntoIterator<Item = (bool, f32)>) -> Option<usize> {
    slots
        .into_iter()
        .map(|(valid, conf)| if valid { conf } else { f32::NEG_INFINITY })
        .enumerate()
        .min_by(|(i, a), (j, b)| a.total_cmp(b).then(i.cmp(j)))
        .map(|(i, _)| i)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::frame::frame_rng;

    /// A 2 × 4 m agent at the origin, standing, with the given confidence and validity.
    pub(crate) fn agent(conf: f32, valid: bool) -> Agent {
        Agent {
            bbox: AgentBox {
                center: Vec2::ZERO,
                width: 2.0,
                length: 4.0,
                yaw: 0.0,
            },
            velocity: Vec2::ZERO,
            confidence: conf,
            valid,
        }
    }

    fn straight_frame(speed: f32) -> GtFrame {
        let d = speed * 0.2;
        GtFrame {
            frame_id: 0,
            ego_traj: (0..=15).map(|t| Vec2::new(0.0, d * t as f32)).collect(),
            ego_disp: vec![d; 15],
            drive_path: vec![Vec2::ZERO, Vec2::new(0.0, 60.0)],
            agents: vec![],
        }
    }

    #[test]
    fn trajectory_passes_the_waypoint_at_the_arrival_time() {
        // Start 10 m to the right of (0, 20), arrive in 2 s: v = (-5, 0); at t = 10 steps (2 s)
        // the agent is on the waypoint, at t = 15 (3 s) 5 m past it.
        let (v, m) = generate_trajectory(Vec2::new(10.0, 20.0), Vec2::new(0.0, 20.0), 2.0, 15, 0.2);
        assert_eq!(v, Vec2::new(-5.0, 0.0));
        assert!(m[10].dist(Vec2::new(0.0, 20.0)) < 1e-5);
        assert!(m[15].dist(Vec2::new(-5.0, 20.0)) < 1e-5);
        let plan = InsertionPlan {
            role: Role::Threatening,
            start_kind: StartKind::Near,
            start: Vec2::new(10.0, 20.0),
            waypoint: Vec2::new(0.0, 20.0),
            waypoint_arc_m: 20.0,
            arrival_s: 2.0,
            width: 2.0,
            length: 4.5,
        };
        let a = InsertedAgent::from_plan(plan, 15, 0.2);
        assert!((a.yaw - std::f32::consts::PI).abs() < 1e-6);
        assert_eq!(a.speed(), 5.0);
        assert_eq!(a.as_agent(1.0).bbox.center, Vec2::new(10.0, 20.0));
    }

    #[test]
    fn lowest_confidence_prefers_padding_then_low_confidence() {
        assert_eq!(lowest_confidence_slot(&[]), None);
        let a = [
            agent(0.9, true),
            agent(0.2, true),
            agent(0.2, true),
            agent(0.5, true),
        ];
        assert_eq!(lowest_confidence_slot(&a), Some(1));
        let b = [agent(0.9, true), agent(0.2, true), agent(0.99, false)];
        assert_eq!(lowest_confidence_slot(&b), Some(2));
    }

    #[test]
    fn threatening_plans_aim_at_the_ego_on_time() {
        let cfg = AugmentConfig::paper();
        let f = straight_frame(10.0); // 2 m per step
        for id in 0..200 {
            let mut rng = frame_rng(1, id);
            let p = sample_plan(&mut rng, &cfg, &f, Role::Threatening);
            // Waypoint on the path at the ego's position after k steps, k in [3, 15].
            assert_eq!(p.waypoint.x, 0.0);
            let k = p.waypoint_arc_m / 2.0;
            assert!(
                (3.0..=15.0).contains(&k) && (k - k.round()).abs() < 1e-4,
                "{k}"
            );
            assert!((p.arrival_s - k * 0.2).abs() <= 0.4 + 1e-5);
            let r = (p.start - p.waypoint).norm();
            assert!((6.0 - 1e-4..=15.0 * 1.119).contains(&r), "{r}");
        }
    }

    #[test]
    fn non_threatening_plans_start_far_and_arrive_late() {
        let cfg = AugmentConfig::paper();
        let f = straight_frame(10.0);
        for id in 0..200 {
            let mut rng = frame_rng(2, id);
            let p = sample_plan(&mut rng, &cfg, &f, Role::NonThreatening);
            let r = p.start.norm();
            assert!((25.0 - 1e-3..=40.0 + 1e-3).contains(&r), "{r}");
            assert!((4.0..=8.0).contains(&p.arrival_s));
            assert!(p.waypoint.x == 0.0 && (0.0..=60.0).contains(&p.waypoint.y));
        }
    }
}
