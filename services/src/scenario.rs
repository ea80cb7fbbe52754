//! Run-time scenario injection: a what-if test of the planner. The longitudinal process hands
//! its agent set (perception's boxes, classes, scores and 5 Hz motion) to
//! [`ScenarioInjector::apply`], which asks `aligndrive_augment::ScenarioPlan::inject` for a
//! virtual agent and writes it over the lowest-confidence slot of a private copy; the agent
//! encoder, the longitudinal module and the collision-aware selection then see it like any
//! perceived agent. Perception's sample is never modified.

use aligndrive_augment::{
    AgentBox, AgentTrack, AugmentConfig, InjectOutcome, ScenarioContext, ScenarioPlan, Vec2,
};
use aligndrive_config::Config;
use aligndrive_contracts::layout::DECODED_BOX_DIM;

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
    /// `det.boxes [N_a, 10]`.
    pub boxes: &'a [f32],
    /// `det.cls [N_a, classes]` logits.
    pub cls: &'a [f32],
    /// `det.score [N_a]`.
    pub score: &'a [f32],
    /// `motion.traj_5hz [N_a, T+1, 2]`.
    pub traj: &'a [f32],
}

/// Applies one [`ScenarioPlan`] to the agent sets of a run. Buffers are allocated once; only
/// `ScenarioPlan::inject` itself allocates (its result), on the frames the plan acts on.
#[derive(Debug)]
pub struct ScenarioInjector {
    plan: ScenarioPlan,
    aug: AugmentConfig,
    classes: usize,
    steps: usize,
    tracks: Vec<AgentTrack>,
    path: Vec<Vec2>,
    boxes: Vec<f32>,
    cls: Vec<f32>,
    score: Vec<f32>,
    traj: Vec<f32>,
    injected: u64,
}

impl ScenarioInjector {
    /// An injector for the configuration's sizes; the plan's time grid is planning's
    /// (`step_dt`, `horizon`).
    pub fn new(plan: ScenarioPlan, cfg: &Config) -> Result<Self, ScenarioError> {
        let (m, p) = (&cfg.model, &cfg.planning);
        let aug = AugmentConfig {
            step_s: p.step_dt,
            horizon_s: p.horizon as f32 * p.step_dt,
            // Run-time injection follows the paper's Algorithm 1 (roles, arrival times).
            ..AugmentConfig::paper()
        };
        aug.validate()
            .map_err(|e| ScenarioError::Config(e.to_string()))?;
        let (na, steps) = (m.det_queries, p.steps());
        Ok(Self {
            plan,
            aug,
            classes: m.det_classes,
            steps,
            tracks: (0..na)
                .map(|_| AgentTrack {
                    bbox: AgentBox {
                        center: Vec2::ZERO,
                        width: 0.0,
                        length: 0.0,
                        yaw: 0.0,
                    },
                    motion: Vec::with_capacity(steps),
                    confidence: 0.0,
                    valid: true,
                })
                .collect(),
            path: Vec::with_capacity(p.path_waypoints + 1),
            boxes: vec![0.0; na * DECODED_BOX_DIM],
            cls: vec![0.0; na * m.det_classes],
            score: vec![0.0; na],
            traj: vec![0.0; na * steps * 2],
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
    /// lowest-confidence slot. `path` is the drive path the ego follows (`[W, 2]`, lidar
    /// frame), `ego_speed` its speed. The flag says whether an agent was injected.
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
        let s = self.steps;
        let nc = self.classes;
        for (a, t) in self.tracks.iter_mut().enumerate() {
            let b = &agents.boxes[a * DECODED_BOX_DIM..(a + 1) * DECODED_BOX_DIM];
            t.bbox = AgentBox {
                center: Vec2::new(b[0], b[1]),
                width: b[3],
                length: b[4],
                yaw: b[6],
            };
            t.motion.clear();
            t.motion.extend(
                agents.traj[a * s * 2..(a + 1) * s * 2]
                    .chunks_exact(2)
                    .map(|q| Vec2::new(q[0], q[1])),
            );
            t.confidence = agents.score[a];
            t.valid = agents.score[a].is_finite();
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
        self.boxes.copy_from_slice(agents.boxes);
        self.cls.copy_from_slice(agents.cls);
        self.score.copy_from_slice(agents.score);
        self.traj.copy_from_slice(agents.traj);
        let k = injection.slot;
        let ag = &injection.agent;
        let b0 = ag.box_at(0);
        self.boxes[k * DECODED_BOX_DIM..(k + 1) * DECODED_BOX_DIM].copy_from_slice(&[
            b0.center.x,
            b0.center.y,
            0.0,
            b0.width,
            b0.length,
            AGENT_HEIGHT,
            b0.yaw,
            ag.velocity.x,
            ag.velocity.y,
            0.0,
        ]);
        let row = &mut self.cls[k * nc..(k + 1) * nc];
        row.fill(-CLASS_LOGIT);
        row[VIRTUAL_AGENT_CLASS] = CLASS_LOGIT;
        self.score[k] = self.aug.inserted_confidence;
        for (t, q) in self.traj[k * s * 2..(k + 1) * s * 2]
            .chunks_exact_mut(2)
            .enumerate()
        {
            let p = ag.motion[t.min(ag.motion.len().saturating_sub(1))];
            q[0] = p.x;
            q[1] = p.y;
        }
        self.injected += 1;
        (
            AgentSet {
                boxes: &self.boxes,
                cls: &self.cls,
                score: &self.score,
                traj: &self.traj,
            },
            true,
        )
    }
}
