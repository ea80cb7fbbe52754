//! One frame through the configured algorithm: the official augmentation ([`crate::official`],
//! default) or the paper's Algorithms 1 and 2 (eligibility, insertion, relabel, verification).

use rand::RngExt;
use tracing::trace;

use crate::config::{Algorithm, AugmentConfig};
use crate::error::FrameError;
use crate::frame::{Agent, GtFrame, frame_rng};
use crate::geometry::Plane;
use crate::insertion::{InsertedAgent, Role, lowest_confidence_slot, sample_plan, select_role};
use crate::official::two_hz::TwoHzPlan;
use crate::official::{OfficialPlan, Scene, replaced_slot};
use crate::relabel::{Relabel, is_safe, relabel};

/// How the labels of an augmented frame were produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RelabelKind {
    /// The original trajectory was already safe: labels unchanged.
    Unchanged,
    /// The paper's uniform β was safe at every step.
    PaperScale,
    /// The paper's β left an unsafe step; a smaller verified-safe β was used.
    Refined,
}

/// A successful insertion.
#[derive(Debug, Clone, PartialEq)]
pub struct Insertion {
    /// The inserted agent and its trajectory.
    pub agent: InsertedAgent,
    /// The slot it took.
    pub slot: usize,
    /// The agent it replaced (`None` for a padding slot).
    pub replaced: Option<Agent>,
    /// How the labels changed.
    pub relabel: RelabelKind,
    /// β from Algorithm 2 (1 when unchanged).
    pub beta_paper: f32,
    /// β applied (1 when unchanged).
    pub beta: f32,
    /// Draws needed (1 = first).
    pub attempts: u32,
}

/// A virtual car inserted by the official augmentation.
#[derive(Debug, Clone, PartialEq)]
pub struct OfficialInsertion {
    /// The car, the distances, the safe distance and both targets (the 5 Hz branch, which
    /// the SOTA training reads).
    pub plan: OfficialPlan,
    /// The 2 Hz branch: its own car and 2 Hz targets (recorded, not inserted).
    pub two_hz: TwoHzPlan,
    /// The slot it took.
    pub slot: usize,
    /// The agent it replaced (`None` for a padding slot).
    pub replaced: Option<Agent>,
}

impl OfficialInsertion {
    /// The inserted agent at t = 0 with the given confidence ([`VirtualCar::as_agent`] of the
    /// 5 Hz car, steps of `step_s`).
    ///
    /// [`VirtualCar::as_agent`]: crate::official::virtual_car::VirtualCar::as_agent
    pub fn as_agent(&self, confidence: f32, step_s: f32) -> Agent {
        self.plan.car.as_agent(confidence, step_s)
    }
}

/// What happened to a frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// Ego travel over the horizon below δ: never augmented (Algorithm 1, line 10).
    Stationary {
        /// The travel (m).
        travel_m: f32,
    },
    /// The α draw said no.
    NotSampled,
    /// The frame has no agent slot to replace.
    NoSlot,
    /// An agent was inserted.
    Inserted(Insertion),
    /// Official: the ego ends less than `official.min_travel_m` from its start (the official
    /// `valid_flag = False`); the frame is left unchanged.
    TooShort {
        /// The straight-line travel (m).
        travel_m: f32,
    },
    /// Official: a virtual car was inserted; the labels are its defensive target.
    Official(Box<OfficialInsertion>),
    /// Every draw was unusable (too fast, a "non-threatening" agent that threatened, or a
    /// threat no β could avoid); the frame is left unchanged.
    Rejected {
        /// The role drawn.
        role: Role,
        /// Draws tried (`max_attempts`).
        attempts: u32,
    },
}

impl Outcome {
    /// Code stored in `aug_status` (documented in docs/augmentation.md).
    pub fn status_code(&self) -> u8 {
        match self {
            Outcome::Stationary { .. } => 0,
            Outcome::NotSampled => 1,
            Outcome::NoSlot => 2,
            Outcome::Inserted(i) => match i.relabel {
                RelabelKind::Unchanged => 3,
                RelabelKind::PaperScale => 4,
                RelabelKind::Refined => 5,
            },
            Outcome::Rejected { .. } => 6,
            Outcome::TooShort { .. } => 7,
            Outcome::Official(o) => {
                if o.plan.defensive.kept {
                    8
                } else {
                    9
                }
            }
        }
    }

    /// A short human-readable name.
    pub fn name(&self) -> &'static str {
        match self.status_code() {
            0 => "stationary",
            1 => "not sampled",
            2 => "no agent slot",
            3 => "inserted, labels unchanged",
            4 => "inserted, paper beta",
            5 => "inserted, refined beta",
            6 => "rejected",
            7 => "too short (official)",
            8 => "official car, original kept",
            _ => "official car, stopped",
        }
    }

    /// The paper's insertion, if any.
    pub fn insertion(&self) -> Option<&Insertion> {
        match self {
            Outcome::Inserted(i) => Some(i),
            _ => None,
        }
    }

    /// The official insertion, if any.
    pub fn official(&self) -> Option<&OfficialInsertion> {
        match self {
            Outcome::Official(o) => Some(o),
            _ => None,
        }
    }
}

/// A frame after augmentation: the new ground truth and what was done.
#[derive(Debug, Clone, PartialEq)]
pub struct AugmentedFrame {
    /// Ground truth to train on (equal to the input unless an agent was inserted).
    pub frame: GtFrame,
    /// What happened.
    pub outcome: Outcome,
}

/// Augments one frame with `cfg.algorithm`. Deterministic in `(cfg, frame)`: the random
/// stream is [`frame_rng`]`(cfg.seed, frame.frame_id)`.
///
/// Official: a frame whose ego ends less than `official.min_travel_m` away is
/// [`Outcome::TooShort`]; else with probability α a virtual car takes a slot
/// ([`replaced_slot`]) and the labels become its defensive target (which the official rules
/// may keep equal to the original; the official code gives no per-step distance guarantee).
///
/// Paper guarantees: a stationary frame is returned unchanged; a non-threatening insertion never
/// changes the labels; every inserted agent stays at least `safe_distance_m` from the
/// returned ego trajectory at every step t = 0..=T.
pub fn augment_frame(frame: &GtFrame, cfg: &AugmentConfig) -> Result<AugmentedFrame, FrameError> {
    cfg.validate()
        .map_err(|e| FrameError::InvalidConfig(e.to_string()))?;
    frame.validate()?;
    let steps = cfg.horizon_steps();
    if frame.steps() != steps {
        return Err(FrameError::Length {
            what: "ego_disp",
            expected: steps,
            found: frame.steps(),
            fix: "the config's horizon_s / step_s must match the frame's steps",
        });
    }
    let unchanged = |outcome| AugmentedFrame {
        frame: frame.clone(),
        outcome,
    };
    if cfg.algorithm == Algorithm::Official {
        return Ok(augment_official(frame, cfg));
    }
    let travel_m = frame.travel_m(steps);
    if travel_m < cfg.displacement_threshold_m {
        return Ok(unchanged(Outcome::Stationary { travel_m }));
    }
    let mut rng = frame_rng(cfg.seed, frame.frame_id);
    if rng.random::<f32>() >= cfg.insert_probability {
        return Ok(unchanged(Outcome::NotSampled));
    }
    let Some(slot) = lowest_confidence_slot(&frame.agents) else {
        return Ok(unchanged(Outcome::NoSlot));
    };
    let role = select_role(&mut rng, cfg);
    for attempt in 1..=cfg.max_attempts {
        let plan = sample_plan(&mut rng, cfg, frame, role);
        let agent = InsertedAgent::from_plan(plan, steps, cfg.step_s);
        if agent.speed() > cfg.max_agent_speed_mps {
            trace!(
                frame = frame.frame_id,
                attempt,
                speed = agent.speed(),
                "redraw: too fast"
            );
            continue;
        }
        let labels = match role {
            // A non-threatening agent must not change the labels; if the draw threatens, redraw.
            Role::NonThreatening => {
                if !is_safe(&frame.ego_traj, &agent.motion, cfg.safe_distance_m) {
                    trace!(
                        frame = frame.frame_id,
                        attempt, "redraw: non-threatening agent threatens"
                    );
                    continue;
                }
                Relabel::Unchanged
            }
            Role::Threatening => relabel(frame, &agent.motion, cfg),
        };
        let mut out = frame.clone();
        let (kind, beta_paper, beta) = match labels {
            Relabel::Unchanged => (RelabelKind::Unchanged, 1.0, 1.0),
            Relabel::Scaled(r) => {
                out.ego_disp = r.disp;
                out.ego_traj = r.traj;
                let kind = if r.refined {
                    RelabelKind::Refined
                } else {
                    RelabelKind::PaperScale
                };
                (kind, r.beta_paper, r.beta)
            }
            Relabel::Unsafe { .. } => {
                trace!(frame = frame.frame_id, attempt, "redraw: no safe beta");
                continue;
            }
        };
        let replaced = frame.agents[slot].valid.then_some(frame.agents[slot]);
        out.agents[slot] = agent.as_agent(cfg.inserted_confidence);
        return Ok(AugmentedFrame {
            frame: out,
            outcome: Outcome::Inserted(Insertion {
                agent,
                slot,
                replaced,
                relabel: kind,
                beta_paper,
                beta,
                attempts: attempt,
            }),
        });
    }
    Ok(unchanged(Outcome::Rejected {
        role,
        attempts: cfg.max_attempts,
    }))
}

/// The official path of [`augment_frame`] (config and frame already validated).
fn augment_official(frame: &GtFrame, cfg: &AugmentConfig) -> AugmentedFrame {
    let unchanged = |outcome| AugmentedFrame {
        frame: frame.clone(),
        outcome,
    };
    let scene = Scene::from_frame(frame, cfg);
    let travel_m = scene.travel_m();
    if travel_m < cfg.official.min_travel_m {
        return unchanged(Outcome::TooShort { travel_m });
    }
    let mut rng = frame_rng(cfg.seed, frame.frame_id);
    if rng.random::<f32>() >= cfg.insert_probability {
        return unchanged(Outcome::NotSampled);
    }
    let Some(slot) = replaced_slot(&frame.agents, cfg.official.num_agents) else {
        return unchanged(Outcome::NoSlot);
    };
    let plan = crate::official::plan(&scene, &mut rng, cfg);
    let two_hz = crate::official::two_hz::plan(&scene, &mut rng, cfg);
    let ins = OfficialInsertion {
        replaced: frame.agents[slot].valid.then_some(frame.agents[slot]),
        slot,
        plan,
        two_hz,
    };
    let mut out = frame.clone();
    out.ego_traj = ins.plan.defensive.traj.clone();
    out.ego_disp = out.ego_traj.windows(2).map(|w| w[0].dist(w[1])).collect();
    out.agents[slot] = ins.as_agent(cfg.inserted_confidence, cfg.step_s);
    AugmentedFrame {
        frame: out,
        outcome: Outcome::Official(Box::new(ins)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{AgentBox, Plane, Vec2};

    fn frame(step_m: f32) -> GtFrame {
        let agent = |x: f32, conf: f32| Agent {
            bbox: AgentBox {
                center: Vec2::new(x, 30.0),
                width: 2.0,
                length: 4.5,
                yaw: 0.0,
            },
            velocity: Vec2::ZERO,
            confidence: conf,
            valid: true,
        };
        GtFrame {
            frame_id: 17,
            ego_traj: (0..=15)
                .map(|t| Vec2::new(0.0, step_m * t as f32))
                .collect(),
            ego_disp: vec![step_m; 15],
            drive_path: vec![Vec2::ZERO, Vec2::new(0.0, 80.0)],
            agents: vec![agent(-20.0, 0.8), agent(20.0, 0.3), agent(25.0, 0.6)],
        }
    }

    fn always() -> AugmentConfig {
        AugmentConfig {
            insert_probability: 1.0,
            ..AugmentConfig::paper()
        }
    }

    #[test]
    fn stationary_threshold_by_hand() {
        // 15 × 0.033 m = 0.495 m < δ = 0.5 m: skipped even with α = 1.
        let out = augment_frame(&frame(0.033), &always()).unwrap();
        assert!(
            matches!(out.outcome, Outcome::Stationary { travel_m } if (travel_m - 0.495).abs() < 1e-5)
        );
        assert_eq!(out.frame, frame(0.033));
        // 15 × 0.034 m = 0.51 m: eligible.
        let out = augment_frame(&frame(0.034), &always()).unwrap();
        assert!(!matches!(out.outcome, Outcome::Stationary { .. }));
    }

    #[test]
    fn alpha_zero_and_empty_slots_leave_the_frame_alone() {
        let none = AugmentConfig {
            insert_probability: 0.0,
            ..AugmentConfig::paper()
        };
        assert_eq!(
            augment_frame(&frame(2.0), &none).unwrap().outcome,
            Outcome::NotSampled
        );
        let mut f = frame(2.0);
        f.agents.clear();
        assert_eq!(
            augment_frame(&f, &always()).unwrap().outcome,
            Outcome::NoSlot
        );
    }

    #[test]
    fn insertion_replaces_the_lowest_confidence_agent() {
        let f = frame(2.0);
        let out = augment_frame(&f, &always()).unwrap();
        let Outcome::Inserted(ins) = &out.outcome else {
            panic!("{:?}", out.outcome)
        };
        assert_eq!(ins.slot, 1); // confidence 0.3
        assert_eq!(ins.replaced, Some(f.agents[1]));
        assert_eq!(out.frame.agents[1].confidence, 1.0);
        assert_eq!(out.frame.agents[1].bbox.center, ins.agent.motion[0]);
        assert_eq!(out.frame.agents[0], f.agents[0]);
        assert_eq!(out.frame.agents[2], f.agents[2]);
        // Reproducible.
        assert_eq!(augment_frame(&f, &always()).unwrap(), out);
    }

    #[test]
    fn bad_config_and_bad_frames_are_errors_not_panics() {
        let cfg = AugmentConfig {
            threat_probability: 2.0,
            ..always()
        };
        let e = augment_frame(&frame(2.0), &cfg).unwrap_err();
        assert!(e.to_string().contains("threat_probability"), "{e}");
        let mut f = frame(2.0);
        f.ego_disp.truncate(10);
        f.ego_traj.truncate(11);
        let e = augment_frame(&f, &always()).unwrap_err();
        assert!(e.to_string().contains("horizon_s"), "{e}");
    }
}
