//! Run-time scenario injection: a what-if test of the planner. The longitudinal process hands
//! its agent inputs (perception's `det.anchor`, `det.cls` and `det.traj`, the tensors the
//! official longitudinal head reads) to [`ScenarioInjector::apply`], which asks
//! `aligndrive_augment::ScenarioPlan::inject` for a virtual agent and writes it over the
//! lowest-confidence slot of a private copy; the head's agent preparation (top-k, corners at
//! 5 Hz) and the rule-based selection then see it like any perceived agent. Perception's sample
//! is never modified.

use aligndrive_augment::{
    AgentBox, AgentTrack, AugmentConfig, InjectOutcome, Plane, ScenarioContext, ScenarioPlan, Vec2,
};
use aligndrive_config::Config;
use aligndrive_contracts::layout::BOX_DIM;
use aligndrive_model::perception::TRAJ_STEPS;

/// Class given to a virtual agent (Bench2Drive's `car`).
pub const VIRTUAL_AGENT_CLASS: usize = 0;
/// Logit magnitude of a virtual agent's class row (σ(8) ≈ 0.9997).
const CLASS_LOGIT: f32 = 8.0;
/// Height of a virtual agent's box (m).
const AGENT_HEIGHT: f32 = 1.5;

/// Why a scenario cannot run with this configuration.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ScenarioError {
    /// The augmentation settings derived from the planning section are invalid.
    #[error("scenario: {0}")]
    Config(String),
}

/// The agent set of one frame, as the planning modules read it (row-major slices).
#[derive(Debug, Clone, Copy)]
pub struct AgentSet<'a> {
    /// Box states `[N_a, 11]` (`X,Y,Z,log W,log L,log H,SIN,COS,VX,VY,VZ`).
    pub anchor: &'a [f32],
    /// Class logits `[N_a, classes]`.
    pub cls: &'a [f32],
    /// Per-step trajectories at 2 Hz `[N_a, 6, 2]`.
    pub traj: &'a [f32],
}

/// Applies one [`ScenarioPlan`] to the agent sets of a run. Buffers are allocated once; only
/// `ScenarioPlan::inject` itself allocates (its result), on the frames the plan acts on.
#[derive(Debug)]
pub struct ScenarioInjector {
    plan: ScenarioPlan,
    aug: AugmentConfig,
    classes: usize,
    tracks: Vec<AgentTrack>,
    path: Vec<Vec2>,
    anchor: Vec<f32>,
    cls: Vec<f32>,
    traj: Vec<f32>,
    injected: u64,
}

/// Seconds between the steps of `det.traj` (the official 2 Hz agent trajectory).
const TRAJ_DT: f32 = 0.5;

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

impl ScenarioInjector {
    /// An injector for the configuration's sizes; the plan's time grid is the agent
    /// trajectory's (6 steps of 0.5 s, the official `det.traj`).
    pub fn new(plan: ScenarioPlan, cfg: &Config) -> Result<Self, ScenarioError> {
        let m = &cfg.model;
        // The paper's preset on the 2 Hz grid: a threat's waypoint step spans 0.5..3 s (the
        // preset's 5 Hz range [3, 15] is 0.6..3 s).
        let aug = AugmentConfig {
            step_s: TRAJ_DT,
            horizon_s: TRAJ_STEPS as f32 * TRAJ_DT,
            threat_step_range: [1, TRAJ_STEPS],
            ..AugmentConfig::paper()
        };
        aug.validate()
            .map_err(|e| ScenarioError::Config(e.to_string()))?;
        let na = m.det_queries;
        Ok(Self {
            plan,
            aug,
            classes: m.det_classes,
            tracks: (0..na)
                .map(|_| AgentTrack {
                    bbox: AgentBox {
                        center: Vec2::ZERO,
                        width: 0.0,
                        length: 0.0,
                        yaw: 0.0,
                    },
                    motion: Vec::with_capacity(TRAJ_STEPS + 1),
                    confidence: 0.0,
                    valid: true,
                })
                .collect(),
            path: Vec::with_capacity(cfg.drive_path.path_points + 1),
            anchor: vec![0.0; na * BOX_DIM],
            cls: vec![0.0; na * m.det_classes],
            traj: vec![0.0; na * TRAJ_STEPS * 2],
            injected: 0,
        })
    }

    /// The plan.
    pub fn plan(&self) -> &ScenarioPlan {
        &self.plan
    }

    /// Frames a virtual agent was injected into so far.
    pub fn injected(&self) -> u64 {
        self.injected
    }

    /// The agent set the planner should see for `frame`: `agents` itself when the plan does
    /// not act on this frame (or finds no slot), else a copy with the virtual agent in the
    /// lowest-confidence slot. `path` is the drive path the ego follows (`[W, 2]` absolute,
    /// lidar frame), `ego_speed` its speed. The flag says whether an agent was injected.
    pub fn apply<'a>(
        &'a mut self,
        frame: u64,
        ego_speed: f32,
        path: &[f32],
        agents: AgentSet<'a>,
    ) -> (AgentSet<'a>, bool) {
        if !self.plan.applies_to(frame) {
            return (agents, false);
        }
        let (s, nc) = (TRAJ_STEPS, self.classes);
        for (a, t) in self.tracks.iter_mut().enumerate() {
            let b = &agents.anchor[a * BOX_DIM..(a + 1) * BOX_DIM];
            let center = Vec2::new(b[0], b[1]);
            t.bbox = AgentBox {
                center,
                width: b[3].exp(),
                length: b[4].exp(),
                yaw: b[6].atan2(b[7]),
            };
            t.motion.clear();
            t.motion.push(center);
            let mut p = center;
            for q in agents.traj[a * s * 2..(a + 1) * s * 2].chunks_exact(2) {
                p = Vec2::new(p.x + q[0], p.y + q[1]);
                t.motion.push(p);
            }
            let conf = agents.cls[a * nc..(a + 1) * nc]
                .iter()
                .fold(f32::NEG_INFINITY, |m, &x| m.max(x));
            t.confidence = sigmoid(conf);
            t.valid = t.confidence.is_finite();
        }
        // The path from the ego origin, so arc lengths count from the ego.
        self.path.clear();
        self.path.push(Vec2::ZERO);
        self.path
            .extend(path.chunks_exact(2).map(|q| Vec2::new(q[0], q[1])));
        let ctx = ScenarioContext {
            frame,
            drive_path: &self.path,
            ego_speed_mps: ego_speed.max(0.0),
        };
        let injection = match self.plan.inject(&ctx, &self.tracks, &self.aug) {
            InjectOutcome::Inserted(i) => i,
            _ => return (agents, false),
        };
        self.anchor.copy_from_slice(agents.anchor);
        self.cls.copy_from_slice(agents.cls);
        self.traj.copy_from_slice(agents.traj);
        let k = injection.slot;
        let ag = &injection.agent;
        let b0 = ag.box_at(0);
        self.anchor[k * BOX_DIM..(k + 1) * BOX_DIM].copy_from_slice(&[
            b0.center.x,
            b0.center.y,
            0.0,
            b0.width.max(1e-3).ln(),
            b0.length.max(1e-3).ln(),
            AGENT_HEIGHT.ln(),
            b0.yaw.sin(),
            b0.yaw.cos(),
            ag.velocity.x,
            ag.velocity.y,
            0.0,
        ]);
        let row = &mut self.cls[k * nc..(k + 1) * nc];
        row.fill(-CLASS_LOGIT);
        row[VIRTUAL_AGENT_CLASS] = CLASS_LOGIT;
        let last = ag.motion.len().saturating_sub(1);
        for (t, q) in self.traj[k * s * 2..(k + 1) * s * 2]
            .chunks_exact_mut(2)
            .enumerate()
        {
            let (a, b) = (ag.motion[t.min(last)], ag.motion[(t + 1).min(last)]);
            q[0] = b.x - a.x;
            q[1] = b.y - a.y;
        }
        self.injected += 1;
        (
            AgentSet {
                anchor: &self.anchor,
                cls: &self.cls,
                traj: &self.traj,
            },
            true,
        )
    }
}
