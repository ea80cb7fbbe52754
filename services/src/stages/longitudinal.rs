//! Longitudinal: the paths topic (trigger) and the features topic of the same frame (agents
//! and map, read in place) in; the plan topic out. The official longitudinal head
//! (`head.longitudinal_head`) writes its candidates, scores and prepared agents straight into
//! the loaned sample; the official rule-based selection then reads them there and writes its
//! choice, flags and final 5 Hz waypoints behind them. An optional [`ScenarioInjector`] adds a
//! virtual agent to the agent inputs first (run-time what-if testing).
//!
//! The selection's `is_stuck` input (the official `motion_plan_head.is_stuck`, set by the
//! agent's creep state machine on the previous frame) is tracked here with the controller's
//! own [`CreepState`] on the same inputs the control process uses (the ego speed at capture
//! and this head's light state), so no topic has to flow back from control.

use aligndrive_config::Config;
use aligndrive_contracts::layout::{features as f, paths as p, plan, selection_dims};
use aligndrive_contracts::{TensorLayout, Topic};
use aligndrive_model::control::creep::CreepState;
use aligndrive_model::longitudinal::{
    LongitudinalDims, LongitudinalHead, LongitudinalInputs, LongitudinalLayout,
};
use aligndrive_model::selection::{
    SelectionInputs, SelectionLayout, SelectionSummary, Selector, light_state_from_f32,
};
use aligndrive_nn::Vb;
use aligndrive_runtime::stage::FrameContext;
use aligndrive_runtime::{Stage, StageError};

use super::{BuildError, stage_err, tensor};
use crate::scenario::{AgentSet, ScenarioInjector};

const INPUTS: [Topic; 2] = [Topic::Paths, Topic::Features];
const READS_PATHS: [&str; 4] = [p::PATH_STEP, p::PATH_ABS, p::PATH_LOGITS, p::PATH_MODE_FEAT];
const READS_FEATURES: [&str; 7] = [
    f::DET_ANCHOR,
    f::DET_CLS,
    f::DET_TRAJ,
    f::MAP_ANCHOR,
    f::MAP_CLS,
    f::MAP_FINAL_FEAT,
    f::MAP_FINAL_EMBED,
];

/// The longitudinal stage: head, selection and the creep tracker.
#[derive(Debug)]
pub struct LongitudinalStage {
    head: LongitudinalHead,
    head_layout: LongitudinalLayout,
    selector: Selector,
    selection_layout: SelectionLayout,
    control: aligndrive_config::ControlConfig,
    creep: CreepState,
    is_stuck: bool,
    scenario: Option<ScenarioInjector>,
    last: Option<SelectionSummary>,
    /// Neutral inputs for [`Stage::warm_up`] (dropped after it).
    warm: Option<(TensorLayout, Vec<f32>, TensorLayout, Vec<f32>)>,
}

/// The plan of one frame from planning's inputs, written into `output` (a plan payload):
/// shared by the process adapter and by single-process what-if tests.
pub struct PlanInputs<'a> {
    /// Frame id (the scenario acts on it).
    pub frame: u64,
    /// Ego speed at capture (m/s).
    pub ego_speed: f32,
    /// Whether this frame may update the temporal state (the creep tracker behind the
    /// selection's `is_stuck`): false for an invalid input, so that the next frame is planned
    /// as if this one had been dropped ([`aligndrive_runtime::stage::FrameContext::learn`]).
    pub learn: bool,
    /// `path.step [M, 15, 2]`.
    pub path_step: &'a [f32],
    /// `path.abs [M, 15, 2]`.
    pub path_abs: &'a [f32],
    /// `path.logits [M]`.
    pub path_logits: &'a [f32],
    /// `path.mode_feat [M, C]`.
    pub mode_feat: &'a [f32],
    /// Perception's agents.
    pub agents: AgentSet<'a>,
    /// `map.anchor [N_m, 2P]`.
    pub map_anchor: &'a [f32],
    /// `map.cls [N_m, classes]`.
    pub map_cls: &'a [f32],
    /// `map.final_feat [N_m, C]`.
    pub map_feat: &'a [f32],
    /// `map.final_embed [N_m, C]`.
    pub map_embed: &'a [f32],
}

impl LongitudinalStage {
    /// Builds the head from `root` (the checkpoint root) and the selection from `[selection]`,
    /// and checks that the plan contract starts with the head's and the selection's layouts.
    pub fn new(
        cfg: &Config,
        root: &Vb,
        scenario: Option<ScenarioInjector>,
    ) -> Result<Self, BuildError> {
        let head = LongitudinalHead::load(
            root,
            &cfg.longitudinal,
            LongitudinalDims::from_config(&cfg.model),
        )
        .map_err(|e| BuildError::Model(e.to_string()))?;
        let head_layout = LongitudinalLayout::new(&head);
        let dims = selection_dims(cfg);
        let selector =
            Selector::new(&cfg.selection, dims).map_err(|e| BuildError::Model(e.to_string()))?;
        let selection_layout = SelectionLayout::new(dims);
        let contract = TensorLayout::plan(cfg)?;
        let first = head_layout.len() + selection_layout.len();
        if contract.len() < first {
            return Err(BuildError::Contract {
                topic: "longitudinal/plan",
                detail: format!(
                    "the head and the selection write {first} floats, the contract holds {}",
                    contract.len()
                ),
            });
        }
        let (paths, features) = (TensorLayout::paths(cfg)?, TensorLayout::features(cfg)?);
        let (np, nf) = (
            super::neutral_payload(cfg, &paths)?,
            super::neutral_payload(cfg, &features)?,
        );
        Ok(Self {
            head,
            head_layout,
            selector,
            selection_layout,
            control: cfg.control.clone(),
            creep: CreepState::default(),
            is_stuck: false,
            scenario,
            last: None,
            warm: Some((paths, np, features, nf)),
        })
    }

    /// The selection of the last planned frame.
    pub fn last_selection(&self) -> Option<SelectionSummary> {
        self.last
    }

    /// The scenario being injected, if any.
    pub fn scenario(&self) -> Option<&ScenarioInjector> {
        self.scenario.as_ref()
    }

    /// Plans one frame into `output` (a plan payload of `out_layout`).
    pub fn plan(
        &mut self,
        x: &PlanInputs<'_>,
        output: &mut [f32],
        out_layout: &TensorLayout,
    ) -> Result<SelectionSummary, StageError> {
        // The path the ego most likely follows: the scenario places its agent along it.
        let best = aligndrive_nn::argmax(x.path_logits).unwrap_or(0);
        let w2 = x.path_abs.len() / x.path_logits.len().max(1);
        let (agents, _injected) = match self.scenario.as_mut() {
            Some(s) => s.apply(
                x.frame,
                x.ego_speed,
                &x.path_abs[best * w2..(best + 1) * w2],
                x.agents,
            ),
            None => (x.agents, false),
        };
        let (hl, sl) = (self.head_layout.len(), self.selection_layout.len());
        if out_layout.len() < hl + sl {
            return Err(StageError(format!(
                "plan sample holds {} floats, the head and the selection write {}",
                out_layout.len(),
                hl + sl
            )));
        }
        let (head_buf, rest) = output.split_at_mut(hl);
        let mut outs = self.head_layout.split(head_buf).map_err(stage_err)?;
        self.head
            .forward(
                &LongitudinalInputs {
                    det_anchor: agents.anchor,
                    det_cls: agents.cls,
                    det_traj: agents.traj,
                    map_anchor: x.map_anchor,
                    map_cls: x.map_cls,
                    map_feat: x.map_feat,
                    map_embed: x.map_embed,
                    drive_paths: x.path_step,
                    mode_feature: x.mode_feat,
                },
                &mut outs,
            )
            .map_err(stage_err)?;
        let light_state = light_state_from_f32(outs.light_state[0]).map_err(stage_err)?;
        let mut sel = self
            .selection_layout
            .split(&mut rest[..sl])
            .map_err(stage_err)?;
        let summary = self
            .selector
            .select(
                &SelectionInputs {
                    mode_logits: x.path_logits,
                    candidates: outs.candidates,
                    scores: outs.scores,
                    drive_paths: x.path_step,
                    agent_corners: outs.agent_corners,
                    agent_confidence: outs.agent_confidence,
                    agent_class: outs.agent_class,
                    light_state,
                    ego_speed: x.ego_speed,
                    is_stuck: self.is_stuck,
                },
                &mut sel,
            )
            .map_err(stage_err)?;
        // The agent's creep state after this frame feeds the next frame's selection; an
        // invalid frame leaves it as it was.
        if x.learn {
            self.is_stuck = self
                .creep
                .update(&self.control, f64::from(x.ego_speed), light_state);
        }
        self.last = Some(summary);
        Ok(summary)
    }
}

impl Stage for LongitudinalStage {
    fn inputs(&self) -> &[Topic] {
        &INPUTS
    }

    fn output(&self) -> Topic {
        Topic::Plan
    }

    fn reads(&self, k: usize) -> &[&'static str] {
        if k == 0 {
            &READS_PATHS
        } else {
            &READS_FEATURES
        }
    }

    fn process(
        &mut self,
        ctx: &FrameContext,
        inputs: &[&[f32]],
        layouts: &[&TensorLayout],
        output: &mut [f32],
        out_layout: &TensorLayout,
    ) -> Result<(), StageError> {
        let (pl, pa) = (layouts[0], inputs[0]);
        let (fl, fe) = (layouts[1], inputs[1]);
        for (dst, src) in plan::PASS_THROUGH {
            out_layout
                .tensor_mut(output, dst)
                .map_err(stage_err)?
                .copy_from_slice(tensor(pl, pa, src)?);
        }
        let x = PlanInputs {
            frame: ctx.frame_id,
            ego_speed: ctx.ego[3],
            learn: ctx.learn,
            path_step: tensor(pl, pa, p::PATH_STEP)?,
            path_abs: tensor(pl, pa, p::PATH_ABS)?,
            path_logits: tensor(pl, pa, p::PATH_LOGITS)?,
            mode_feat: tensor(pl, pa, p::PATH_MODE_FEAT)?,
            agents: AgentSet {
                anchor: tensor(fl, fe, f::DET_ANCHOR)?,
                cls: tensor(fl, fe, f::DET_CLS)?,
                traj: tensor(fl, fe, f::DET_TRAJ)?,
            },
            map_anchor: tensor(fl, fe, f::MAP_ANCHOR)?,
            map_cls: tensor(fl, fe, f::MAP_CLS)?,
            map_feat: tensor(fl, fe, f::MAP_FINAL_FEAT)?,
            map_embed: tensor(fl, fe, f::MAP_FINAL_EMBED)?,
        };
        self.plan(&x, output, out_layout).map(|_| ())
    }

    fn warm_up(&mut self, output: &mut [f32], out_layout: &TensorLayout) -> Result<(), StageError> {
        let Some((pl, pa, fl, fe)) = self.warm.take() else {
            return Ok(());
        };
        let ctx = FrameContext {
            frame_id: u64::MAX,
            sensor_time_ns: 0,
            ego: [0.0; 4],
            learn: false, // a warm-up leaves no temporal memory behind
        };
        // Without the scenario: warm-up must not count as an injection.
        let scenario = self.scenario.take();
        let r = self.process(&ctx, &[&pa, &fe], &[&pl, &fl], output, out_layout);
        self.scenario = scenario;
        self.creep = CreepState::default();
        self.is_stuck = false;
        self.last = None;
        r
    }
}
