//! The official rule-based selection (post-process) of the longitudinal candidates, `fast`
//! collision mode, as `official:projects_sp/mmdet3d_plugin/models/longitudinal_planning/
//! longitudinal_planning_module.py` (`post_process` → `process_outputs` → `find_winner` →
//! `obtain_scored_waypoints` → `select_final_waypoints`, `reset_indices`) and
//! `score_module/compute_b2d_score_wyh.py` (`score_prediction`, `refine_trajs`,
//! `evaluate_coll_fast`, `batch_exact_rect_distance`, `socre_collision`). Rules, in order:
//!
//! 1. path mode = first argmax of the plan head's mode logits; its `C` speed candidates
//!    (per-step) and their longitudinal logits (the reference score).
//! 2. red light (`light_state == 1`) and not stuck, and the path's absolute waypoint 2 has
//!    |x| < 1 m: `+light_boost` to the reference of candidates `0..light_boost_candidates`.
//! 3. agents: confidence ≥ 0.3 and class not ignored; per step only proper rectangles count.
//! 4. each candidate gets a zero step prefixed, is speed-limited from `ego_speed`, and becomes
//!    ego rectangles (2.042 × 0.925 half sizes, start heading 1.57). Per step: SAT overlap with
//!    any agent, or exact gap < 0.3 m (hard) / < 0.05 m (soft) is a collision; t = 0 is dropped
//!    from the score (but an overlap there is `current_collision`); the first colliding step
//!    gives the time score ([`time_score`]).
//! 5. scores used: soft when stuck, else hard. The first candidate in descending reference
//!    order with rule ≥ 0.6 wins; otherwise (fallbacks) the best rule score if > 0, else, stuck
//!    and colliding now, the best reference, else candidate 0 — and when no candidate passed,
//!    everything is redone with the soft scores (the soft retry).
//! 6. `fastest_threshold` = highest candidate index with rule > 0.6 (zeros when none).
//! 7. close loop: the chosen candidate's step lengths are placed on its drive path
//!    ([`geometry::place_on_polyline`], linear extrapolation past the end) → absolute 5 Hz
//!    waypoints.
//!
//! Ties in the descending sorts are broken by the lower index (a stable sort); the official
//! `torch.argsort` is not stable, so an exact tie there is implementation-defined.

pub mod geometry;
mod outputs;
mod rule_score;
mod speed_limit;

use aligndrive_config::SelectionConfig;
use nalgebra::Point2;

use geometry::{Pose, Rect, corners_along_steps, place_on_polyline, signed_rect_distance};
pub use outputs::{
    SCALARS, SelectionBuffers, SelectionLayout, SelectionOutputs, SelectionSummary, TensorEntry,
};
pub use rule_score::time_score;
pub use speed_limit::limit_steps;

/// Sizes of the selection inputs (the longitudinal head's).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SelectionDims {
    /// Drive-path modes (6).
    pub modes: usize,
    /// Speed candidates per mode (5).
    pub candidates: usize,
    /// Future steps per candidate at 5 Hz (15); agents have `steps + 1` (t = 0 first).
    pub steps: usize,
    /// Points per drive path (per-step, 15 at 2 m).
    pub path_points: usize,
    /// Agents handed to selection (the longitudinal head's top 30).
    pub agents: usize,
}

impl SelectionDims {
    /// The released SOTA model's sizes.
    pub const SOTA: Self = Self {
        modes: 6,
        candidates: 5,
        steps: 15,
        path_points: 15,
        agents: 30,
    };
}

/// One frame's inputs, borrowed straight from the longitudinal head's outputs (row-major).
#[derive(Debug, Clone, Copy)]
pub struct SelectionInputs<'a> {
    /// Plan head mode logits of the last layer, `[modes]`.
    pub mode_logits: &'a [f32],
    /// Longitudinal candidates per mode and speed, per-step displacements at 5 Hz,
    /// `[modes, candidates, steps, 2]` (official `longitudinal_prediction[-1]`).
    pub candidates: &'a [f32],
    /// Longitudinal logits `[modes, candidates]` (official `longitudinal_scores[-1]`).
    pub scores: &'a [f32],
    /// Each mode's 2 m drive path, per-step, `[modes, path_points, 2]`.
    pub drive_paths: &'a [f32],
    /// The selected agents' corners at 5 Hz in the ego frame, `[agents, steps + 1, 4, 2]`
    /// (official `longitudinal_agent_corner[-1]`, t = 0 first).
    pub agent_corners: &'a [f32],
    /// Their confidence (max sigmoid), `[agents]`.
    pub agent_confidence: &'a [f32],
    /// Their class index (argmax) as a float holding an integer, `[agents]`.
    pub agent_class: &'a [f32],
    /// Traffic light state 0..=3 (1 = red).
    pub light_state: u8,
    /// Ego speed (m/s).
    pub ego_speed: f32,
    /// The controller's creep state of the previous frame (`motion_plan_head.is_stuck`).
    pub is_stuck: bool,
}

/// Which fallback of `select_final_waypoints` chose the candidate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fallback {
    /// A candidate reached the threshold.
    None,
    /// None reached it: the best rule score (> 0).
    BestRule,
    /// All scored 0, stuck and colliding now: the best reference score.
    StuckReference,
    /// All scored 0: candidate 0 (the slowest).
    First,
}

impl Fallback {
    /// A stable small integer for topics and fixtures: 0 none, 1 best rule, 2 stuck reference,
    /// 3 first.
    pub fn code(self) -> u8 {
        match self {
            Fallback::None => 0,
            Fallback::BestRule => 1,
            Fallback::StuckReference => 2,
            Fallback::First => 3,
        }
    }
}

/// Why a frame could not be selected; the caller treats it as a bad sample (safe stop).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SelectionError {
    /// A slice has the wrong length.
    #[error(
        "selection input `{name}` has {got} values, expected {expected} ({shape}); the \
         longitudinal outputs do not match the selection sizes"
    )]
    Shape {
        /// Which input.
        name: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
        /// The expected shape in words.
        shape: String,
    },
    /// A value is NaN or infinite.
    #[error(
        "selection input `{name}`[{index}] is {value}, not finite; the upstream stage emitted garbage"
    )]
    NonFinite {
        /// Which input.
        name: &'static str,
        /// Flat index.
        index: usize,
        /// The value.
        value: f32,
    },
    /// A class id is not a non-negative integer.
    #[error("agent_class[{index}] = {value} is not a class index (a non-negative integer)")]
    BadClass {
        /// Agent index.
        index: usize,
        /// The value.
        value: f32,
    },
    /// The light state is out of range or not an integer.
    #[error("light_state {0} is not one of 0..=3 (0 none, 1-3 traffic_light_0/1/2)")]
    BadLightState(u8),
    /// The configuration does not fit the sizes.
    #[error("[selection] does not fit the selection sizes: {0}")]
    Config(String),
}

/// The light state from its topic value (`long.light_state`, an integral f32 in 0..=3).
pub fn light_state_from_f32(v: f32) -> Result<u8, SelectionError> {
    if v.is_finite() && v.fract() == 0.0 && (0.0..=3.0).contains(&v) {
        Ok(v as u8)
    } else if v.is_finite() {
        Err(SelectionError::BadLightState(v.clamp(0.0, 255.0) as u8))
    } else {
        Err(SelectionError::NonFinite {
            name: "light_state",
            index: 0,
            value: v,
        })
    }
}

/// The selection with its scratch buffers (no allocation per frame).
#[derive(Debug, Clone)]
pub struct Selector {
    cfg: SelectionConfig,
    dims: SelectionDims,
    steps0: Vec<f32>,
    limited: Vec<f32>,
    ego: Vec<Rect>,
    agent_ok: Vec<bool>,
    wp_arc: Vec<f32>,
    path_abs: Vec<f32>,
    path_arc: Vec<f32>,
    projected: Vec<f32>,
    order: Vec<usize>,
    spare: Vec<usize>,
}

impl Selector {
    /// A selector for `dims` with the `[selection]` rules.
    pub fn new(cfg: &SelectionConfig, dims: SelectionDims) -> Result<Self, SelectionError> {
        if dims.modes == 0
            || dims.candidates == 0
            || dims.steps == 0
            || dims.path_points == 0
            || dims.agents == 0
        {
            return Err(SelectionError::Config(format!(
                "every size must be positive, got {dims:?}"
            )));
        }
        let mut problems = cfg.problems();
        cfg.validate_sizes(dims.candidates, dims.path_points, &mut problems);
        if let Some((k, m)) = problems.first() {
            return Err(SelectionError::Config(format!("{k}: {m}")));
        }
        let t1 = dims.steps + 1;
        Ok(Self {
            cfg: cfg.clone(),
            dims,
            steps0: vec![0.0; t1 * 2],
            limited: vec![0.0; t1 * 2],
            ego: vec![Rect::from_slice(&[0.0; 8]); t1],
            agent_ok: vec![false; dims.agents],
            wp_arc: vec![0.0; t1],
            path_abs: vec![0.0; (dims.path_points + 1) * 2],
            path_arc: vec![0.0; dims.path_points + 1],
            projected: vec![0.0; t1 * 2],
            order: vec![0; dims.candidates],
            spare: vec![0; dims.candidates],
        })
    }

    /// The sizes this selector was built for.
    pub fn dims(&self) -> SelectionDims {
        self.dims
    }

    fn check(&self, inp: &SelectionInputs) -> Result<(), SelectionError> {
        let d = self.dims;
        let t1 = d.steps + 1;
        let shapes: [(&'static str, &[f32], usize); 7] = [
            ("mode_logits", inp.mode_logits, d.modes),
            (
                "candidates",
                inp.candidates,
                d.modes * d.candidates * d.steps * 2,
            ),
            ("scores", inp.scores, d.modes * d.candidates),
            ("drive_paths", inp.drive_paths, d.modes * d.path_points * 2),
            ("agent_corners", inp.agent_corners, d.agents * t1 * 8),
            ("agent_confidence", inp.agent_confidence, d.agents),
            ("agent_class", inp.agent_class, d.agents),
        ];
        for (name, v, expected) in shapes {
            if v.len() != expected {
                return Err(SelectionError::Shape {
                    name,
                    expected,
                    got: v.len(),
                    shape: shape_of(name, d),
                });
            }
            if let Some(index) = v.iter().position(|x| !x.is_finite()) {
                return Err(SelectionError::NonFinite {
                    name,
                    index,
                    value: v[index],
                });
            }
        }
        if !inp.ego_speed.is_finite() {
            return Err(SelectionError::NonFinite {
                name: "ego_speed",
                index: 0,
                value: inp.ego_speed,
            });
        }
        if let Some(index) = inp
            .agent_class
            .iter()
            .position(|&c| c < 0.0 || c.fract() != 0.0)
        {
            return Err(SelectionError::BadClass {
                index,
                value: inp.agent_class[index],
            });
        }
        if inp.light_state > 3 {
            return Err(SelectionError::BadLightState(inp.light_state));
        }
        Ok(())
    }

    /// Runs the selection of one frame, writing every tensor into `out` (views of the plan
    /// sample, [`SelectionLayout::split`], or [`SelectionBuffers::outputs`]); returns the
    /// typed scalars.
    pub fn select(
        &mut self,
        inp: &SelectionInputs,
        out: &mut SelectionOutputs<'_>,
    ) -> Result<SelectionSummary, SelectionError> {
        self.check(inp)?;
        let SelectionDims {
            candidates: nc,
            steps: nt,
            path_points: np,
            agents: na,
            ..
        } = self.dims;
        let t1 = nt + 1;
        if out.waypoints.len() != nt * 2 || out.min_gap.len() != nc * t1 {
            return Err(SelectionError::Config(format!(
                "the output views are not sized for {:?}; carve them with SelectionLayout",
                self.dims
            )));
        }
        let cfg = &self.cfg;

        let mode = first_argmax(inp.mode_logits);
        let scores = &inp.scores[mode * nc..(mode + 1) * nc];
        let reference_candidate = first_argmax(scores);
        out.reference_scores.copy_from_slice(scores);
        let path = &inp.drive_paths[mode * np * 2..(mode + 1) * np * 2];

        // Red-light boost on the not-turning path.
        let k = cfg.not_turning_waypoint;
        let lateral: f32 = (0..=k).map(|i| path[2 * i]).fold(0.0, |a, x| a + x);
        let red_light_boost =
            inp.light_state == 1 && !inp.is_stuck && lateral.abs() < cfg.not_turning_lateral;
        if red_light_boost {
            for s in &mut out.reference_scores[..cfg.light_boost_candidates] {
                *s += cfg.light_boost;
            }
        }

        // Agents the rules look at.
        for (n, ok) in self.agent_ok.iter_mut().enumerate() {
            let class = inp.agent_class[n] as u32;
            *ok = inp.agent_confidence[n] >= cfg.agent_min_confidence
                && !cfg.ignored_classes.contains(&class);
        }

        // Collision and gap per candidate and step.
        let mut current_collision = false;
        let start = Pose {
            position: Point2::origin(),
            yaw: cfg.ego_start_heading,
        };
        for c in 0..nc {
            let cand = &inp.candidates[(mode * nc + c) * nt * 2..(mode * nc + c + 1) * nt * 2];
            self.steps0[..2].fill(0.0);
            self.steps0[2..].copy_from_slice(cand);
            limit_steps(
                &self.steps0,
                inp.ego_speed,
                cfg.max_accel,
                cfg.max_brake,
                cfg.step_dt,
                &mut self.limited,
            );
            corners_along_steps(
                &self.limited,
                start,
                cfg.ego_half_length,
                cfg.ego_half_width,
                cfg.heading_hold_distance,
                &mut self.ego,
            );
            let (mut first_hard, mut first_soft) = (None, None);
            for t in 0..t1 {
                let mut overlap = false;
                let mut gap = f32::INFINITY;
                for n in 0..na {
                    let off = (n * t1 + t) * 8;
                    let agent = Rect::from_slice(&inp.agent_corners[off..off + 8]);
                    if !self.agent_ok[n] || !agent.is_proper() {
                        gap = gap.min(100.0);
                        continue;
                    }
                    let d = signed_rect_distance(&self.ego[t], &agent);
                    overlap |= d < 0.0;
                    gap = gap.min(d.max(0.0));
                }
                out.overlap[c * t1 + t] = flag(overlap);
                out.min_gap[c * t1 + t] = gap;
                if t == 0 {
                    current_collision |= overlap;
                    continue;
                }
                if first_hard.is_none() && (overlap || gap < cfg.hard_gap) {
                    first_hard = Some(t - 1);
                }
                if first_soft.is_none() && (overlap || gap < cfg.soft_gap) {
                    first_soft = Some(t - 1);
                }
            }
            out.first_collision_hard[c] = first_hard.unwrap_or(nt) as f32;
            out.first_collision_soft[c] = first_soft.unwrap_or(nt) as f32;
            out.rule_hard[c] = time_score(first_hard, nt);
            out.rule_soft[c] = time_score(first_soft, nt);
        }

        // Choice, fallbacks, soft retry.
        let first: &[f32] = if inp.is_stuck {
            out.rule_soft
        } else {
            out.rule_hard
        };
        let mut pick = self.choose(out.reference_scores, first, inp, current_collision);
        out.rule_used.copy_from_slice(first);
        let soft_retry = pick.fallback != Fallback::None;
        if soft_retry {
            pick = self.choose(out.reference_scores, out.rule_soft, inp, current_collision);
            out.rule_used.copy_from_slice(out.rule_soft);
        }
        let used: &[f32] = if inp.is_stuck || soft_retry {
            out.first_collision_soft
        } else {
            out.first_collision_hard
        };
        for (f, &k) in out.collides.iter_mut().zip(used.iter()) {
            *f = flag(k < nt as f32);
        }

        // Final waypoints.
        let chosen = &inp.candidates[(mode * nc + pick.winner) * nt * 2..][..nt * 2];
        if self.cfg.close_loop {
            self.place_on_path(chosen, path, out.waypoints);
        } else {
            cumsum_into(chosen, out.waypoints);
        }
        match pick.fastest {
            Some(j) => cumsum_into(
                &inp.candidates[(mode * nc + j) * nt * 2..][..nt * 2],
                out.fastest_waypoints,
            ),
            None => out.fastest_waypoints.fill(0.0),
        }

        let summary = SelectionSummary {
            mode,
            candidate: pick.winner,
            reference_candidate,
            fastest_threshold: pick.fastest,
            current_collision,
            red_light_boost,
            soft_retry,
            fallback: pick.fallback,
        };
        *out.mode = mode as f32;
        *out.candidate = pick.winner as f32;
        *out.reference_candidate = reference_candidate as f32;
        *out.fastest_threshold = pick.fastest.map_or(-1.0, |j| j as f32);
        *out.current_collision = flag(current_collision);
        *out.red_light_boost = flag(red_light_boost);
        *out.soft_retry = flag(soft_retry);
        *out.fallback = f32::from(pick.fallback.code());
        *out.is_stuck = flag(inp.is_stuck);
        Ok(summary)
    }

    /// Official `select_final_waypoints` for one sample.
    fn choose(
        &mut self,
        reference: &[f32],
        rule: &[f32],
        inp: &SelectionInputs,
        current_collision: bool,
    ) -> Pick {
        let thr = self.cfg.rule_threshold;
        descending_order(reference, &mut self.order);
        if let Some(pa) = self.cfg.preferred_candidate {
            prefer(&mut self.order, &mut self.spare, reference, pa);
        }
        let fastest = (0..rule.len()).rev().find(|&j| rule[j] > thr);
        if let Some(&winner) = self.order.iter().find(|&&j| rule[j] >= thr) {
            return Pick {
                winner,
                fallback: Fallback::None,
                fastest,
            };
        }
        let best = first_argmax(rule);
        let (winner, fallback) = if rule[best] > 0.0 {
            (best, Fallback::BestRule)
        } else if inp.is_stuck && current_collision {
            (first_argmax(reference), Fallback::StuckReference)
        } else {
            (0, Fallback::First)
        };
        Pick {
            winner,
            fallback,
            fastest,
        }
    }

    /// Official `project_stepwise_waypoints_to_drivepath` + difference + cumsum.
    fn place_on_path(&mut self, steps: &[f32], path: &[f32], out: &mut [f32]) {
        let nt = steps.len() / 2;
        let np = path.len() / 2;
        self.wp_arc[0] = 0.0;
        for t in 0..nt {
            self.wp_arc[t + 1] = self.wp_arc[t] + norm2(steps[2 * t], steps[2 * t + 1]);
        }
        self.path_abs[..2].fill(0.0);
        self.path_arc[0] = 0.0;
        for k in 0..np {
            let (dx, dy) = (path[2 * k], path[2 * k + 1]);
            self.path_abs[2 * k + 2] = self.path_abs[2 * k] + dx;
            self.path_abs[2 * k + 3] = self.path_abs[2 * k + 1] + dy;
            self.path_arc[k + 1] = self.path_arc[k] + norm2(dx, dy);
        }
        place_on_polyline(
            &self.wp_arc,
            &self.path_arc,
            &self.path_abs,
            &mut self.projected,
        );
        let (mut x, mut y) = (0.0f32, 0.0f32);
        for t in 0..nt {
            x += self.projected[2 * t + 2] - self.projected[2 * t];
            y += self.projected[2 * t + 3] - self.projected[2 * t + 1];
            out[2 * t] = x;
            out[2 * t + 1] = y;
        }
    }
}

/// The expected shape of an input in words (only built for an error message).
fn shape_of(name: &str, d: SelectionDims) -> String {
    let t1 = d.steps + 1;
    match name {
        "mode_logits" => format!("[{}]", d.modes),
        "candidates" => format!("[{}, {}, {}, 2]", d.modes, d.candidates, d.steps),
        "scores" => format!("[{}, {}]", d.modes, d.candidates),
        "drive_paths" => format!("[{}, {}, 2]", d.modes, d.path_points),
        "agent_corners" => format!("[{}, {t1}, 4, 2]", d.agents),
        _ => format!("[{}]", d.agents),
    }
}

struct Pick {
    winner: usize,
    fallback: Fallback,
    fastest: Option<usize>,
}

fn flag(b: bool) -> f32 {
    if b { 1.0 } else { 0.0 }
}

fn norm2(x: f32, y: f32) -> f32 {
    (x * x + y * y).sqrt()
}

/// First index of the largest value (torch.argmax on CPU picks the first maximum).
fn first_argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

/// Stable descending argsort (ties: lower index first).
fn descending_order(v: &[f32], order: &mut [usize]) {
    for (i, o) in order.iter_mut().enumerate() {
        *o = i;
    }
    order.sort_by(|&a, &b| v[b].total_cmp(&v[a]));
}

/// Official `reset_indices` (`perferred_anchor`): when the preferred candidate's reference
/// score reaches the second best and the best is not candidate 0, the preferred one goes
/// first, the previous best second, the rest in their order.
fn prefer(order: &mut [usize], spare: &mut [usize], reference: &[f32], pa: usize) {
    if order.len() < 2 {
        return;
    }
    let suggested = order[0];
    if !(reference[pa] >= reference[order[1]] && suggested != 0) {
        return;
    }
    spare.copy_from_slice(order);
    order[0] = pa;
    let mut k = 1;
    if suggested != pa {
        order[1] = suggested;
        k = 2;
    }
    for &j in spare.iter() {
        if j != pa && j != suggested {
            order[k] = j;
            k += 1;
        }
    }
}

fn cumsum_into(steps: &[f32], out: &mut [f32]) {
    let (mut x, mut y) = (0.0f32, 0.0f32);
    for t in 0..steps.len() / 2 {
        x += steps[2 * t];
        y += steps[2 * t + 1];
        out[2 * t] = x;
        out[2 * t + 1] = y;
    }
}

#[cfg(test)]
mod tests;
