//! Run-time scenario injection: a [`ScenarioPlan`] parsed from `KIND@key=value,...` that
//! inserts a virtual agent into the live agent set, for fault-injection style tests of the
//! longitudinal planner. [`ScenarioPlan::inject`] is a pure function of its inputs.

use std::fmt;
use std::str::FromStr;

use rand::RngExt;

use crate::config::AugmentConfig;
use crate::error::ScenarioParseError;
use crate::frame::frame_rng;
use crate::geometry::{AgentBox, Plane, Vec2, point_at};
use crate::insertion::{
    InsertedAgent, InsertionPlan, Role, StartKind, lowest_confidence_index, sample_far_position,
};

/// The grammar, quoted in every parse error.
pub const GRAMMAR: &str = "\
scenario grammar: KIND[@key=value[,key=value]...]
  KIND               insert
  frame=N            run-time frame to act on (default: every frame)
  role=threat|safe   threatening or non-threatening (aliases: threatening, nonthreat,
                     non-threatening); default threat
  start=near|far     default near for threat, far for safe
  speed=M/S          agent speed > 0; the start then lies speed * arrival from the waypoint
  waypoint=M         arc length of the waypoint along the drive path (m, >= 0)
  arrival=S          time at which the agent passes the waypoint (s, > 0)
  side=left|right    side of the path of a near start (default random)
  width=M length=M   box size (m, > 0; default random)
  seed=N             seed for everything not given (default 0)
example: insert@frame=40,role=threat,start=near,speed=6";

/// What a scenario does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScenarioKind {
    /// Insert a virtual agent.
    Insert,
}

/// Side of the drive path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// Left (the path's left normal).
    Left,
    /// Right.
    Right,
}

/// A parsed scenario; unset options are drawn from `seed` and the frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioPlan {
    /// What to do.
    pub kind: ScenarioKind,
    /// Frame to act on; `None` acts on every frame.
    pub frame: Option<u64>,
    /// Role of the agent.
    pub role: Role,
    /// Start kind; `None` follows the role.
    pub start: Option<StartKind>,
    /// Speed (m/s).
    pub speed_mps: Option<f32>,
    /// Waypoint arc length along the drive path (m).
    pub waypoint_m: Option<f32>,
    /// Arrival time at the waypoint (s).
    pub arrival_s: Option<f32>,
    /// Side of a near start.
    pub side: Option<Side>,
    /// Box width (m).
    pub width_m: Option<f32>,
    /// Box length (m).
    pub length_m: Option<f32>,
    /// Seed of the draws.
    pub seed: u64,
}

impl FromStr for ScenarioPlan {
    type Err = ScenarioParseError;

    fn from_str(input: &str) -> Result<Self, ScenarioParseError> {
        let err = |reason: String| ScenarioParseError {
            input: input.to_string(),
            reason,
        };
        let text = input.trim();
        let (kind, rest) = text.split_once('@').unwrap_or((text, ""));
        let kind = match kind.trim() {
            "insert" => ScenarioKind::Insert,
            "" => return Err(err("the KIND before `@` is missing".into())),
            k => return Err(err(format!("unknown KIND `{k}`"))),
        };
        let mut plan = ScenarioPlan {
            kind,
            frame: None,
            role: Role::Threatening,
            start: None,
            speed_mps: None,
            waypoint_m: None,
            arrival_s: None,
            side: None,
            width_m: None,
            length_m: None,
            seed: 0,
        };
        let mut seen: Vec<&str> = Vec::new();
        for pair in rest.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let Some((key, value)) = pair.split_once('=') else {
                return Err(err(format!("`{pair}` is not key=value")));
            };
            let (key, value) = (key.trim(), value.trim());
            if seen.contains(&key) {
                return Err(err(format!("key `{key}` given twice")));
            }
            seen.push(key);
            let bad = |expected: &str| err(format!("`{key}={value}`: expected {expected}"));
            let positive = |v: &str| match v.parse::<f32>() {
                Ok(x) if x.is_finite() && x > 0.0 => Ok(x),
                _ => Err(bad("a number > 0")),
            };
            match key {
                "frame" => {
                    plan.frame = Some(value.parse().map_err(|_| bad("a frame number >= 0"))?)
                }
                "seed" => plan.seed = value.parse().map_err(|_| bad("an integer >= 0"))?,
                "role" => {
                    plan.role = match value {
                        "threat" | "threatening" => Role::Threatening,
                        "safe" | "nonthreat" | "non-threatening" => Role::NonThreatening,
                        _ => return Err(bad("threat or safe")),
                    }
                }
                "start" => {
                    plan.start = Some(match value {
                        "near" => StartKind::Near,
                        "far" => StartKind::Far,
                        _ => return Err(bad("near or far")),
                    })
                }
                "side" => {
                    plan.side = Some(match value {
                        "left" => Side::Left,
                        "right" => Side::Right,
                        _ => return Err(bad("left or right")),
                    })
                }
                "speed" => plan.speed_mps = Some(positive(value)?),
                "arrival" => plan.arrival_s = Some(positive(value)?),
                "width" => plan.width_m = Some(positive(value)?),
                "length" => plan.length_m = Some(positive(value)?),
                "waypoint" => {
                    plan.waypoint_m = Some(match value.parse::<f32>() {
                        Ok(x) if x.is_finite() && x >= 0.0 => x,
                        _ => return Err(bad("a number >= 0")),
                    })
                }
                _ => return Err(err(format!("unknown key `{key}`"))),
            }
        }
        Ok(plan)
    }
}

impl fmt::Display for ScenarioPlan {
    /// The canonical string, which parses back to the same plan.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut parts = Vec::new();
        if let Some(n) = self.frame {
            parts.push(format!("frame={n}"));
        }
        parts.push(match self.role {
            Role::Threatening => "role=threat".into(),
            Role::NonThreatening => "role=safe".into(),
        });
        if let Some(s) = self.start {
            parts.push(format!(
                "start={}",
                if s == StartKind::Near { "near" } else { "far" }
            ));
        }
        let mut num = |k: &str, v: Option<f32>| {
            if let Some(v) = v {
                parts.push(format!("{k}={v}"));
            }
        };
        num("speed", self.speed_mps);
        num("waypoint", self.waypoint_m);
        num("arrival", self.arrival_s);
        num("width", self.width_m);
        num("length", self.length_m);
        if let Some(s) = self.side {
            parts.push(format!(
                "side={}",
                if s == Side::Left { "left" } else { "right" }
            ));
        }
        parts.push(format!("seed={}", self.seed));
        write!(f, "insert@{}", parts.join(","))
    }
}

/// One agent of the live set: box, future centres, confidence, validity.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentTrack {
    /// Box at t = 0.
    pub bbox: AgentBox,
    /// Centres at t = 0..=T (16 positions at 5 Hz over 3 s).
    pub motion: Vec<Vec2>,
    /// Confidence; the lowest valid one is replaced.
    pub confidence: f32,
    /// Whether the slot holds an agent.
    pub valid: bool,
}

/// What the caller knows at run time.
#[derive(Debug, Clone, Copy)]
pub struct ScenarioContext<'a> {
    /// The current frame counter.
    pub frame: u64,
    /// The predicted drive path, starting at the ego (fewer than 2 points: straight ahead).
    pub drive_path: &'a [Vec2],
    /// Current ego speed (m/s): places a threat where the ego will be when it arrives.
    pub ego_speed_mps: f32,
}

/// A successful injection.
#[derive(Debug, Clone, PartialEq)]
pub struct Injection {
    /// The new agent set (same length as the input).
    pub tracks: Vec<AgentTrack>,
    /// The slot that was replaced.
    pub slot: usize,
    /// The virtual agent.
    pub agent: InsertedAgent,
}

/// The result of [`ScenarioPlan::inject`].
#[derive(Debug, Clone, PartialEq)]
pub enum InjectOutcome {
    /// The plan is for another frame; the set is unchanged.
    NotThisFrame,
    /// The agent set has no slot to replace.
    NoSlot,
    /// The agent was inserted.
    Inserted(Injection),
    /// `cfg` is invalid (the message names the field); the set is unchanged.
    InvalidConfig(String),
}

/// Below this ego speed a threat's timing comes from `threat_step_range` instead (m/s).
const SLOW_EGO_MPS: f32 = 0.5;

impl ScenarioPlan {
    /// Whether the plan acts on `frame`.
    pub fn applies_to(&self, frame: u64) -> bool {
        self.frame.is_none_or(|f| f == frame)
    }

    /// Inserts the virtual agent into `tracks`, replacing a padding slot or the valid agent of
    /// lowest confidence. Pure: the same inputs give the same output; unset options are drawn
    /// from ChaCha8(`seed`) on stream `ctx.frame`. The agent's motion has as many steps as the
    /// tracks' (the config's horizon if they have none); sampling ranges come from `cfg`.
    pub fn inject(
        &self,
        ctx: &ScenarioContext<'_>,
        tracks: &[AgentTrack],
        cfg: &AugmentConfig,
    ) -> InjectOutcome {
        if !self.applies_to(ctx.frame) {
            return InjectOutcome::NotThisFrame;
        }
        if let Err(e) = cfg.validate() {
            return InjectOutcome::InvalidConfig(e.to_string());
        }
        let Some(slot) = lowest_confidence_index(tracks.iter().map(|t| (t.valid, t.confidence)))
        else {
            return InjectOutcome::NoSlot;
        };
        let steps = tracks
            .iter()
            .map(|t| t.motion.len().saturating_sub(1))
            .max()
            .filter(|&s| s > 0)
            .unwrap_or_else(|| cfg.horizon_steps());
        let straight = [Vec2::ZERO, Vec2::new(0.0, 100.0)];
        let path = if ctx.drive_path.len() >= 2 {
            ctx.drive_path
        } else {
            &straight[..]
        };
        let mut rng = frame_rng(self.seed, ctx.frame);
        let dt = cfg.step_s;
        let ego_moving = ctx.ego_speed_mps >= SLOW_EGO_MPS;
        let [k0, k1] = cfg.threat_step_range;
        let k = rng.random_range(k0.min(k1)..=k1.max(k0)) as f32;
        let waypoint_m = self.waypoint_m.unwrap_or_else(|| match self.role {
            Role::Threatening if ego_moving => ctx.ego_speed_mps * k * dt,
            Role::Threatening => rng.random_range(5.0..=15.0f32),
            Role::NonThreatening => rng.random_range(0.0..=30.0f32),
        });
        let arrival_s = self.arrival_s.unwrap_or_else(|| match self.role {
            Role::Threatening if ego_moving => (waypoint_m / ctx.ego_speed_mps).max(dt),
            Role::Threatening => k * dt,
            Role::NonThreatening => {
                rng.random_range(cfg.far_arrival_range_s[0]..=cfg.far_arrival_range_s[1])
            }
        });
        let start_kind = self.start.unwrap_or(match self.role {
            Role::Threatening => StartKind::Near,
            Role::NonThreatening => StartKind::Far,
        });
        let (waypoint, tangent) = point_at(path, waypoint_m);
        let side = match self.side {
            Some(Side::Left) => 1.0,
            Some(Side::Right) => -1.0,
            None if rng.random_bool(0.5) => 1.0,
            None => -1.0,
        };
        let start = match (start_kind, self.speed_mps) {
            (StartKind::Near, Some(v)) => waypoint + tangent.left_normal() * (side * v * arrival_s),
            (StartKind::Near, None) => {
                let r = rng.random_range(cfg.near_range_m[0]..=cfg.near_range_m[1]);
                waypoint + tangent.left_normal() * (side * r)
            }
            (StartKind::Far, Some(v)) => {
                let theta = rng.random_range(0.0..std::f32::consts::TAU);
                waypoint + Vec2::from_angle(theta) * (v * arrival_s)
            }
            (StartKind::Far, None) => sample_far_position(&mut rng, cfg, path[0]),
        };
        let width = self
            .width_m
            .unwrap_or_else(|| rng.random_range(cfg.agent_width_m[0]..=cfg.agent_width_m[1]));
        let length = self
            .length_m
            .unwrap_or_else(|| rng.random_range(cfg.agent_length_m[0]..=cfg.agent_length_m[1]));
        let agent = InsertedAgent::from_plan(
            InsertionPlan {
                role: self.role,
                start_kind,
                start,
                waypoint,
                waypoint_arc_m: waypoint_m,
                arrival_s,
                width,
                length,
            },
            steps,
            dt,
        );
        let mut out = tracks.to_vec();
        out[slot] = AgentTrack {
            bbox: agent.box_at(0),
            motion: agent.motion.clone(),
            confidence: cfg.inserted_confidence,
            valid: true,
        };
        InjectOutcome::Inserted(Injection {
            tracks: out,
            slot,
            agent,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tracks() -> Vec<AgentTrack> {
        (0..4)
            .map(|i| AgentTrack {
                bbox: AgentBox {
                    center: Vec2::new(10.0 * i as f32, 30.0),
                    width: 2.0,
                    length: 4.5,
                    yaw: 0.0,
                },
                motion: vec![Vec2::new(10.0 * i as f32, 30.0); 16],
                confidence: [0.9, 0.3, 0.1, 0.5][i],
                valid: true,
            })
            .collect()
    }

    #[test]
    fn parses_the_documented_example() {
        let p: ScenarioPlan = "insert@frame=40,role=threat,start=near,speed=6"
            .parse()
            .unwrap();
        assert_eq!(p.kind, ScenarioKind::Insert);
        assert_eq!(p.frame, Some(40));
        assert_eq!(p.role, Role::Threatening);
        assert_eq!(p.start, Some(StartKind::Near));
        assert_eq!(p.speed_mps, Some(6.0));
        assert_eq!(p.seed, 0);
        let bare: ScenarioPlan = "insert".parse().unwrap();
        assert_eq!(bare.frame, None);
        let q: ScenarioPlan = " insert@ role=safe , waypoint=12.5, side=left, seed=3 "
            .parse()
            .unwrap();
        assert_eq!(q.role, Role::NonThreatening);
        assert_eq!(q.waypoint_m, Some(12.5));
        assert_eq!(q.side, Some(Side::Left));
        // Display round-trips.
        for plan in [p, bare, q] {
            assert_eq!(plan.to_string().parse::<ScenarioPlan>().unwrap(), plan);
        }
    }

    #[test]
    fn parse_errors_name_the_problem_and_quote_the_grammar() {
        for (input, needle) in [
            ("remove@frame=1", "unknown KIND `remove`"),
            ("@frame=1", "KIND"),
            ("insert@frame", "not key=value"),
            ("insert@frame=-1", "frame=-1"),
            ("insert@speed=0", "a number > 0"),
            ("insert@role=angry", "threat or safe"),
            ("insert@colour=red", "unknown key `colour`"),
            ("insert@frame=1,frame=2", "twice"),
        ] {
            let e = input.parse::<ScenarioPlan>().unwrap_err().to_string();
            assert!(e.contains(needle), "{input}: {e}");
            assert!(e.contains("scenario grammar: KIND"), "{e}");
        }
    }

    #[test]
    fn a_threat_at_speed_6_meets_the_ego_at_the_waypoint() {
        // Ego at 10 m/s on a straight path; waypoint 20 m ahead -> the ego is there at 2 s, so the
        // agent (6 m/s, from the right) starts 12 m to the right of (0, 20) and passes it at 2 s.
        let plan: ScenarioPlan = "insert@frame=40,role=threat,speed=6,waypoint=20,side=right"
            .parse()
            .unwrap();
        let path = [Vec2::ZERO, Vec2::new(0.0, 50.0)];
        let ctx = ScenarioContext {
            frame: 40,
            drive_path: &path,
            ego_speed_mps: 10.0,
        };
        let cfg = AugmentConfig::paper();
        let InjectOutcome::Inserted(inj) = plan.inject(&ctx, &tracks(), &cfg) else {
            panic!("expected an insertion")
        };
        assert_eq!(inj.slot, 2); // confidence 0.1
        assert_eq!(inj.tracks.len(), 4);
        assert!(
            (inj.agent.plan.start.x - 12.0).abs() < 1e-4
                && (inj.agent.plan.start.y - 20.0).abs() < 1e-4
        );
        assert!((inj.agent.speed() - 6.0).abs() < 1e-4);
        assert!(inj.agent.motion[10].dist(Vec2::new(0.0, 20.0)) < 1e-3);
        assert_eq!(inj.tracks[2].motion.len(), 16);
        assert_eq!(inj.tracks[2].confidence, 1.0);
        assert_eq!(inj.tracks[0], tracks()[0]);
        // Pure and deterministic.
        assert_eq!(
            plan.inject(&ctx, &tracks(), &cfg),
            InjectOutcome::Inserted(inj)
        );
        // Other frames and empty sets are left alone.
        let other = ScenarioContext { frame: 41, ..ctx };
        assert_eq!(
            plan.inject(&other, &tracks(), &cfg),
            InjectOutcome::NotThisFrame
        );
        assert_eq!(plan.inject(&ctx, &[], &cfg), InjectOutcome::NoSlot);
    }

    #[test]
    fn unset_options_are_drawn_from_the_seed() {
        let path = [Vec2::ZERO, Vec2::new(0.0, 50.0)];
        let cfg = AugmentConfig::paper();
        let run = |s: &str, frame| {
            let plan: ScenarioPlan = s.parse().unwrap();
            let ctx = ScenarioContext {
                frame,
                drive_path: &path,
                ego_speed_mps: 8.0,
            };
            match plan.inject(&ctx, &tracks(), &cfg) {
                InjectOutcome::Inserted(i) => i.agent.plan,
                other => panic!("{other:?}"),
            }
        };
        assert_eq!(run("insert@seed=1", 5), run("insert@seed=1", 5));
        assert_ne!(run("insert@seed=1", 5), run("insert@seed=2", 5));
        let far = run("insert@role=safe", 3);
        assert_eq!(far.start_kind, StartKind::Far);
        assert!((25.0 - 1e-3..=40.0 + 1e-3).contains(&far.start.norm()));
    }
}
