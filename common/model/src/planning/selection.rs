//! Hierarchical selection (paper appendix "Selection and Control", spec §11):
//! 1. the path with the highest confidence (first on ties);
//! 2. its M displacement profiles lifted to 2-D along it at every step (`interp_along`);
//! 3. SparseDrive's collision rescore with HiP-AD's threshold and ego size: ego boxes at steps
//!    1..T (size `ego_length·dim_scale` along the heading × `ego_width·dim_scale`, yaw by the
//!    SparseDrive rule starting at π/2 on the lifted trajectory) against every agent with
//!    `max σ(cls) ≥ score_thresh` at the same step (box size from `det.boxes`, yaw rule from
//!    the box yaw along `motion.traj_5hz`); a colliding profile gets −999 added to its logit;
//! 4. the argmax. If every profile collides the penalty is not applied and `all_collide`
//!    decides: `stop` outputs zero displacement (trajectory at the origin), `no_penalty` keeps
//!    the best-scored profile.

use std::f32::consts::FRAC_PI_2;

use aligndrive_config::planning::AllCollide;
use aligndrive_config::{ModelConfig, PlanningConfig};
use aligndrive_nn::{argmax, sigmoid};

use super::agents::BOX_DIMS;
use super::geometry::{BevBox, check_collision, interp_along, traj_yaw};
use super::{PlanningError, check_len};

/// Added to the logit of a colliding profile.
pub const COLLISION_PENALTY: f32 = -999.0;

/// Inputs of the selection.
#[derive(Clone, Copy, Debug)]
pub struct SelectionInputs<'a> {
    /// Final drive paths `[N_d, 2·W]`.
    pub paths: &'a [f32],
    /// Final path logits `[N_d]`.
    pub path_scores: &'a [f32],
    /// Final displacements `[N_d, M, T+1]`.
    pub displacements: &'a [f32],
    /// Final displacement logits `[N_d, M]`.
    pub long_scores: &'a [f32],
    /// `det.boxes [N_a, 10]`.
    pub boxes: &'a [f32],
    /// `det.cls [N_a, classes]`.
    pub cls: &'a [f32],
    /// `motion.traj_5hz [N_a, T+1, 2]`.
    pub traj: &'a [f32],
}

/// Where the selection writes.
#[derive(Debug)]
pub struct SelectionOutputs<'a> {
    /// The selected trajectory `[T+1, 2]` (lidar frame, m).
    pub trajectory: &'a mut [f32],
    /// The selected displacements `[T+1]` (m along the selected path).
    pub displacement: &'a mut [f32],
    /// The selected path's waypoints `[2·W]` (for the steering controller).
    pub path: &'a mut [f32],
    /// The rescored logits `[M]` of the selected path's profiles.
    pub rescored: &'a mut [f32],
}

/// The decision of one selection.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SelectionResult {
    /// Index of the chosen drive path.
    pub path_index: usize,
    /// Index of the chosen displacement profile.
    pub anchor_index: usize,
    /// Every profile of the chosen path collides.
    pub all_collide: bool,
    /// The output is a stop (zero displacement) by the `stop` rule.
    pub stopped: bool,
}

/// Selection state and buffers.
#[derive(Clone, Debug)]
pub struct Selection {
    n: usize,
    m: usize,
    s: usize,
    w: usize,
    det_n: usize,
    classes: usize,
    score_thresh: f32,
    ego_w: f32,
    ego_l: f32,
    rule: AllCollide,
    traj: Vec<f32>,
    ego_yaw: Vec<f32>,
    agent_yaw: Vec<f32>,
    agent_keep: Vec<usize>,
    collide: Vec<bool>,
}

impl Selection {
    /// From the config (no weights).
    pub fn new(model: &ModelConfig, plan: &PlanningConfig) -> Self {
        let (m, s) = (plan.long_anchors, plan.steps());
        Self {
            n: plan.path_queries,
            m,
            s,
            w: plan.path_waypoints,
            det_n: model.det_queries,
            classes: model.det_classes,
            score_thresh: plan.score_thresh,
            ego_w: plan.ego_length * plan.dim_scale,
            ego_l: plan.ego_width * plan.dim_scale,
            rule: plan.all_collide,
            traj: vec![0.0; m * s * 2],
            ego_yaw: vec![0.0; m * s],
            agent_yaw: vec![0.0; model.det_queries * s],
            agent_keep: Vec::with_capacity(model.det_queries),
            collide: vec![false; m],
        }
    }

    /// Per profile of the last selection: whether it collides.
    pub fn collisions(&self) -> &[bool] {
        &self.collide
    }

    /// Selects. Allocates nothing in steady state.
    pub fn forward(
        &mut self,
        x: &SelectionInputs<'_>,
        out: &mut SelectionOutputs<'_>,
    ) -> Result<SelectionResult, PlanningError> {
        let (n, m, s, w2, na) = (self.n, self.m, self.s, 2 * self.w, self.det_n);
        check_len("paths", x.paths.len(), n * w2)?;
        check_len("path scores", x.path_scores.len(), n)?;
        check_len("displacements", x.displacements.len(), n * m * s)?;
        check_len("long scores", x.long_scores.len(), n * m)?;
        check_len("det.boxes", x.boxes.len(), na * BOX_DIMS)?;
        check_len("det.cls", x.cls.len(), na * self.classes)?;
        check_len("motion.traj_5hz", x.traj.len(), na * s * 2)?;
        check_len("trajectory", out.trajectory.len(), s * 2)?;
        check_len("displacement", out.displacement.len(), s)?;
        check_len("path", out.path.len(), w2)?;
        check_len("rescored", out.rescored.len(), m)?;
        let _span = tracing::debug_span!("selection").entered();
        let path_index = argmax(x.path_scores).ok_or(PlanningError::NonFinite("path scores"))?;
        let path = &x.paths[path_index * w2..(path_index + 1) * w2];
        let disp = &x.displacements[path_index * m * s..(path_index + 1) * m * s];
        for (r, &d) in disp.iter().enumerate() {
            let p = interp_along(path, d);
            self.traj[2 * r] = p[0];
            self.traj[2 * r + 1] = p[1];
        }
        for j in 0..m {
            traj_yaw(
                &self.traj[j * s * 2..(j + 1) * s * 2],
                FRAC_PI_2,
                &mut self.ego_yaw[j * s..(j + 1) * s],
            );
        }
        // agents above the confidence threshold, with their per-step yaw
        self.agent_keep.clear();
        for a in 0..na {
            let conf = x.cls[a * self.classes..(a + 1) * self.classes]
                .iter()
                .map(|&v| sigmoid(v))
                .fold(f32::NEG_INFINITY, f32::max);
            if conf >= self.score_thresh {
                self.agent_keep.push(a);
                let yaw0 = x.boxes[a * BOX_DIMS + 6];
                traj_yaw(
                    &x.traj[a * s * 2..(a + 1) * s * 2],
                    yaw0,
                    &mut self.agent_yaw[a * s..(a + 1) * s],
                );
            }
        }
        for j in 0..m {
            self.collide[j] = (1..s).any(|t| {
                let r = j * s + t;
                let ego = BevBox {
                    x: self.traj[2 * r],
                    y: self.traj[2 * r + 1],
                    w: self.ego_w,
                    l: self.ego_l,
                    yaw: self.ego_yaw[r],
                };
                self.agent_keep.iter().any(|&a| {
                    let bx = &x.boxes[a * BOX_DIMS..(a + 1) * BOX_DIMS];
                    let p = &x.traj[(a * s + t) * 2..(a * s + t) * 2 + 2];
                    let agent = BevBox {
                        x: p[0],
                        y: p[1],
                        w: bx[3],
                        l: bx[4],
                        yaw: self.agent_yaw[a * s + t],
                    };
                    check_collision(&ego, &agent)
                })
            });
        }
        let all_collide = self.collide.iter().all(|&c| c);
        let scores = &x.long_scores[path_index * m..(path_index + 1) * m];
        for ((r, &sc), &col) in out.rescored.iter_mut().zip(scores).zip(&self.collide) {
            let pen = if col && !all_collide {
                COLLISION_PENALTY
            } else {
                0.0
            };
            *r = sc + pen;
        }
        let anchor_index =
            argmax(out.rescored).ok_or(PlanningError::NonFinite("displacement scores"))?;
        let stopped = all_collide && self.rule == AllCollide::Stop;
        if stopped {
            out.trajectory.fill(0.0);
            out.displacement.fill(0.0);
        } else {
            out.trajectory
                .copy_from_slice(&self.traj[anchor_index * s * 2..(anchor_index + 1) * s * 2]);
            out.displacement
                .copy_from_slice(&disp[anchor_index * s..(anchor_index + 1) * s]);
        }
        out.path.copy_from_slice(path);
        Ok(SelectionResult {
            path_index,
            anchor_index,
            all_collide,
            stopped,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aligndrive_config::TINY_TOML;

    /// One straight path (0, 2i), profiles at constant speeds, one agent box per case.
    fn setup(
        rule: AllCollide,
        agent_at: Option<(f32, f32)>,
    ) -> (SelectionResult, Vec<f32>, Vec<f32>, Vec<bool>) {
        let mut cfg = Config::from_toml_str(TINY_TOML, "tiny").expect("tiny config");
        cfg.planning.all_collide = rule;
        let (model, plan) = (&cfg.model, &cfg.planning);
        let mut sel = Selection::new(model, plan);
        let (n, m, s, w, na) = (
            plan.path_queries,
            plan.long_anchors,
            plan.steps(),
            plan.path_waypoints,
            model.det_queries,
        );
        let mut paths = vec![0.0; n * 2 * w];
        for p in 0..n {
            for i in 0..w {
                paths[p * 2 * w + 2 * i] = p as f32 * 3.0; // path 0 straight ahead; others offset
                paths[p * 2 * w + 2 * i + 1] = 2.0 * (i + 1) as f32;
            }
        }
        let mut path_scores = vec![-1.0; n];
        path_scores[0] = 2.0;
        // profile j: speed 2j m/s (j = 0 stands still)
        let disp: Vec<f32> = (0..n)
            .flat_map(|_| (0..m).flat_map(|j| (0..s).map(move |t| 2.0 * j as f32 * 0.2 * t as f32)))
            .collect();
        // the fastest profile scores highest
        let long_scores: Vec<f32> = (0..n).flat_map(|_| (0..m).map(|j| j as f32)).collect();
        let mut boxes = vec![0.0; na * BOX_DIMS];
        let mut cls = vec![-10.0; na * model.det_classes]; // below threshold: ignored
        let mut traj = vec![1e3; na * s * 2];
        if let Some((x, y)) = agent_at {
            boxes[..7].copy_from_slice(&[x, y, -1.0, 4.5, 1.9, 1.5, FRAC_PI_2]);
            cls[0] = 3.0;
            for t in 0..s {
                traj[2 * t] = x;
                traj[2 * t + 1] = y;
            }
        }
        let x = SelectionInputs {
            paths: &paths,
            path_scores: &path_scores,
            displacements: &disp,
            long_scores: &long_scores,
            boxes: &boxes,
            cls: &cls,
            traj: &traj,
        };
        let (mut tr, mut d, mut p, mut r) = (
            vec![0.0; 2 * s],
            vec![0.0; s],
            vec![0.0; 2 * w],
            vec![0.0; m],
        );
        let res = sel
            .forward(
                &x,
                &mut SelectionOutputs {
                    trajectory: &mut tr,
                    displacement: &mut d,
                    path: &mut p,
                    rescored: &mut r,
                },
            )
            .expect("selection");
        (res, tr, r, sel.collisions().to_vec())
    }

    use aligndrive_config::Config;

    #[test]
    fn no_agents_takes_the_best_profile() {
        let (res, tr, r, col) = setup(AllCollide::Stop, None);
        assert_eq!(
            (
                res.path_index,
                res.anchor_index,
                res.all_collide,
                res.stopped
            ),
            (0, 4, false, false)
        );
        assert!(col.iter().all(|&c| !c));
        assert_eq!(r, [0.0, 1.0, 2.0, 3.0, 4.0]);
        // 8 m/s for 3 s along the straight path
        assert!(tr[30].abs() < 1e-5 && (tr[31] - 24.0).abs() < 1e-4);
    }

    #[test]
    fn a_parked_car_ahead_penalises_the_fast_profiles() {
        // a car parked 12 m ahead in the ego lane: profiles reaching it collide
        let (res, _, r, col) = setup(AllCollide::Stop, Some((0.0, 12.0)));
        assert_eq!(col, [false, false, true, true, true]);
        assert_eq!(res.anchor_index, 1);
        assert!(!res.all_collide && !res.stopped);
        assert_eq!(r[2], 2.0 + COLLISION_PENALTY);
    }

    #[test]
    fn all_collide_stops_or_keeps_the_best() {
        // a car on top of the ego: every profile collides (even standing still, from t = 1)
        let (res, tr, r, col) = setup(AllCollide::Stop, Some((0.0, 1.0)));
        assert!(col.iter().all(|&c| c));
        assert!(res.all_collide && res.stopped);
        assert_eq!(r, [0.0, 1.0, 2.0, 3.0, 4.0]); // no penalty applied
        assert!(tr.iter().all(|&v| v == 0.0));
        let (res, tr, _, _) = setup(AllCollide::NoPenalty, Some((0.0, 1.0)));
        assert!(res.all_collide && !res.stopped && res.anchor_index == 4);
        assert!((tr[31] - 24.0).abs() < 1e-4);
    }
}
