//! Longitudinal: the paths topic (trigger) and the features topic of the same frame (agents
//! and map, read in place) in; the plan topic out. Agent re-encode → longitudinal module →
//! collision-aware selection; every block's displacements and scores and the selection are
//! written by the model into the loaned sample. An optional [`ScenarioInjector`] adds a
//! virtual agent to the agent set first (run-time what-if testing).

use aligndrive_config::Config;
use aligndrive_contracts::layout::{features as f, paths as p, plan};
use aligndrive_contracts::{TensorLayout, Topic};
use aligndrive_model::planning::{
    AgentEncoder, AgentInputs, HEAD_PREFIX, Longitudinal, LongitudinalInputs, LongitudinalOutputs,
    Selection, SelectionInputs, SelectionOutputs, SelectionResult,
};
use aligndrive_nn::Vb;
use aligndrive_runtime::stage::FrameContext;
use aligndrive_runtime::{Stage, StageError};

use super::{BuildError, stage_err, tensor};
use crate::scenario::{AgentSet, ScenarioInjector};

const INPUTS: [Topic; 2] = [Topic::Paths, Topic::Features];
const READS_PATHS: [&str; 4] = [p::PATHS, p::PATH_SCORES, p::PATH_FEAT, p::PATH_EMBED];
const READS_FEATURES: [&str; 7] = [
    f::DET_BOXES,
    f::DET_CLS,
    f::DET_SCORE,
    f::MOTION_TRAJ_5HZ,
    f::MAP_FINAL_FEAT,
    f::MAP_FINAL_EMBED,
    f::MAP_SCORE,
];

/// The longitudinal stage.
#[derive(Debug)]
pub struct LongitudinalStage {
    agents: AgentEncoder,
    model: Longitudinal,
    selection: Selection,
    scenario: Option<ScenarioInjector>,
    blocks: usize,
    long_blocks: usize,
    paths: usize,
    path_len: usize,
    c: usize,
    agents_n: usize,
    classes: usize,
    steps: usize,
    map_n: usize,
    last: Option<SelectionResult>,
}

/// The plan of one frame from planning's inputs, written into `output` (a plan payload):
/// shared by the process adapter and by single-process what-if tests.
pub struct PlanInputs<'a> {
    /// Frame id (the scenario acts on it).
    pub frame: u64,
    /// Ego speed at capture (m/s).
    pub ego_speed: f32,
    /// Every block's paths `[L, N_d, 2W]`.
    pub paths: &'a [f32],
    /// Every block's path logits `[L, N_d]`.
    pub path_scores: &'a [f32],
    /// Final path features `[N_d, C]`.
    pub path_feat: &'a [f32],
    /// Final path embeddings `[N_d, C]`.
    pub path_embed: &'a [f32],
    /// The perceived agents.
    pub agents: AgentSet<'a>,
    /// `map.final_feat [N_m, C]`.
    pub map_feat: &'a [f32],
    /// `map.final_embed [N_m, C]`.
    pub map_embed: &'a [f32],
    /// `map.score [N_m]`.
    pub map_score: &'a [f32],
}

impl LongitudinalStage {
    /// Builds the agent encoder, the longitudinal module and the selection from `root` (the
    /// checkpoint root; tensors under `head.onedecoder_head`).
    pub fn new(
        cfg: &Config,
        root: &Vb,
        scenario: Option<ScenarioInjector>,
    ) -> Result<Self, BuildError> {
        let (m, pl) = (&cfg.model, &cfg.planning);
        let head = root.pp(HEAD_PREFIX);
        let layout = TensorLayout::plan(cfg)?;
        if layout.get(plan::SELECTION)?.len != plan::SELECTION_LEN {
            return Err(BuildError::Contract {
                topic: "longitudinal/plan",
                detail: "selection tensor size".into(),
            });
        }
        Ok(Self {
            agents: AgentEncoder::load(m, pl, &head),
            model: Longitudinal::load(m, pl, &head),
            selection: Selection::new(m, pl),
            scenario,
            blocks: m.decoder_layers,
            long_blocks: pl.long_blocks,
            paths: pl.path_queries,
            path_len: 2 * pl.path_waypoints,
            c: m.embed_dims,
            agents_n: m.det_queries,
            classes: m.det_classes,
            steps: pl.steps(),
            map_n: m.map_queries,
            last: None,
        })
    }

    /// The selection of the last frame.
    pub fn last_selection(&self) -> Option<SelectionResult> {
        self.last
    }

    /// The scenario injector, if any.
    pub fn scenario(&self) -> Option<&ScenarioInjector> {
        self.scenario.as_ref()
    }

    /// Plans one frame into `output` (a payload of `out_layout`).
    pub fn plan(
        &mut self,
        x: &PlanInputs<'_>,
        output: &mut [f32],
        out_layout: &TensorLayout,
    ) -> Result<SelectionResult, StageError> {
        let (l, n, w2) = (self.blocks, self.paths, self.path_len);
        if x.paths.len() != l * n * w2 || x.path_scores.len() != l * n {
            return Err(StageError("paths input has another block count".into()));
        }
        let final_paths = &x.paths[(l - 1) * n * w2..];
        let final_scores = &x.path_scores[(l - 1) * n..];
        // The path the ego most likely follows: the scenario places its agent along it.
        let best = aligndrive_nn::argmax(final_scores).unwrap_or(0);
        let (agents, injected) = match self.scenario.as_mut() {
            Some(s) => s.apply(
                x.frame,
                x.ego_speed,
                &final_paths[best * w2..(best + 1) * w2],
                x.agents,
            ),
            None => (x.agents, false),
        };
        self.agents
            .forward(&AgentInputs {
                boxes: agents.boxes,
                cls: agents.cls,
                score: agents.score,
                traj: agents.traj,
            })
            .map_err(stage_err)?;
        let [
            disp,
            long_scores,
            trajectory,
            path,
            profile,
            rescored,
            selection,
        ] = out_layout.split_mut::<7>(output).map_err(stage_err)?;
        self.model
            .forward(
                &LongitudinalInputs {
                    paths: final_paths,
                    path_feat: x.path_feat,
                    path_embed: x.path_embed,
                    agents: self.agents.embed(),
                    map_feat: x.map_feat,
                    map_embed: x.map_embed,
                    map_score: x.map_score,
                },
                &mut LongitudinalOutputs {
                    displacements: disp,
                    scores: long_scores,
                },
            )
            .map_err(stage_err)?;
        let k = self.long_blocks;
        let (nms, nm) = (disp.len() / k, long_scores.len() / k);
        let r = self
            .selection
            .forward(
                &SelectionInputs {
                    paths: final_paths,
                    path_scores: final_scores,
                    displacements: &disp[(k - 1) * nms..],
                    long_scores: &long_scores[(k - 1) * nm..],
                    boxes: agents.boxes,
                    cls: agents.cls,
                    traj: agents.traj,
                },
                &mut SelectionOutputs {
                    trajectory,
                    displacement: profile,
                    path,
                    rescored,
                },
            )
            .map_err(stage_err)?;
        selection.copy_from_slice(&[
            r.path_index as f32,
            r.anchor_index as f32,
            f32::from(u8::from(r.all_collide)),
            f32::from(u8::from(r.stopped)),
            f32::from(u8::from(injected)),
        ]);
        self.last = Some(r);
        Ok(r)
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
        let x = PlanInputs {
            frame: ctx.frame_id,
            ego_speed: ctx.ego[3],
            paths: tensor(pl, pa, p::PATHS)?,
            path_scores: tensor(pl, pa, p::PATH_SCORES)?,
            path_feat: tensor(pl, pa, p::PATH_FEAT)?,
            path_embed: tensor(pl, pa, p::PATH_EMBED)?,
            agents: AgentSet {
                boxes: tensor(fl, fe, f::DET_BOXES)?,
                cls: tensor(fl, fe, f::DET_CLS)?,
                score: tensor(fl, fe, f::DET_SCORE)?,
                traj: tensor(fl, fe, f::MOTION_TRAJ_5HZ)?,
            },
            map_feat: tensor(fl, fe, f::MAP_FINAL_FEAT)?,
            map_embed: tensor(fl, fe, f::MAP_FINAL_EMBED)?,
            map_score: tensor(fl, fe, f::MAP_SCORE)?,
        };
        self.plan(&x, output, out_layout).map(|_| ())
    }

    fn warm_up(&mut self, output: &mut [f32], out_layout: &TensorLayout) -> Result<(), StageError> {
        // Neutral inputs, allocated once here (start-up), without the scenario.
        let (l, n, w2, c) = (self.blocks, self.paths, self.path_len, self.c);
        let (na, s, nm) = (self.agents_n, self.steps, self.map_n);
        let z = |len: usize| vec![0.0f32; len];
        let (paths, scores, feat, embed) = (z(l * n * w2), z(l * n), z(n * c), z(n * c));
        let (boxes, cls, score, traj) = (
            z(na * aligndrive_contracts::layout::DECODED_BOX_DIM),
            vec![-10.0f32; na * self.classes],
            z(na),
            z(na * s * 2),
        );
        let (mf, me, ms) = (z(nm * c), z(nm * c), z(nm));
        let x = PlanInputs {
            frame: u64::MAX,
            ego_speed: 0.0,
            paths: &paths,
            path_scores: &scores,
            path_feat: &feat,
            path_embed: &embed,
            agents: AgentSet {
                boxes: &boxes,
                cls: &cls,
                score: &score,
                traj: &traj,
            },
            map_feat: &mf,
            map_embed: &me,
            map_score: &ms,
        };
        let scenario = self.scenario.take();
        let r = self.plan(&x, output, out_layout).map(|_| ());
        self.scenario = scenario;
        self.last = None;
        r
    }
}
