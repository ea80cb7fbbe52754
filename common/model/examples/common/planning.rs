//! Planning half of the parity comparison: reads `planning_inputs.safetensors` /
//! `planning_expected.safetensors` (written by `tests/reference/export_planning.py`), runs the
//! Rust planner and the PID frame by frame, and compares every output.
//!
//! The planning inputs are **torch's** perception outputs (`export_planning.py --perception`
//! takes them from the perception export of the same frames), so Rust and torch planning see
//! bit-identical inputs and a perception near-tie (e.g. two exactly tied bank confidences at the
//! default config) cannot cascade into planning.

use std::collections::HashMap;
use std::path::Path;

use aligndrive_config::Config;
use aligndrive_model::planning::{PidController, Planner, PlanningBuffers, PlanningInputs};

use super::{FixtureTensor, Row, read_safetensors};

/// The perception outputs the planner reads (names of the perception export).
pub const PERCEPTION_KEYS: [&str; 13] = [
    "features",
    "projection",
    "det.layer_feat",
    "det.layer_embed",
    "map.layer_feat",
    "map.layer_embed",
    "det.boxes",
    "det.cls",
    "det.score",
    "motion.traj_5hz",
    "map.final_feat",
    "map.final_embed",
    "map.score",
];

/// The planning fixtures of one directory.
pub struct PlanningFixtures {
    pub inputs: HashMap<String, FixtureTensor>,
    pub expected: HashMap<String, FixtureTensor>,
}

impl PlanningFixtures {
    /// Reads `dir/planning_inputs.safetensors` and `dir/planning_expected.safetensors`.
    pub fn open(dir: &Path) -> Result<Self, String> {
        Ok(Self {
            inputs: read_safetensors(&dir.join("planning_inputs.safetensors"))?,
            expected: read_safetensors(&dir.join("planning_expected.safetensors"))?,
        })
    }

    /// Number of consecutive frames (`f{k}.features` present).
    pub fn frames(&self) -> usize {
        (0..)
            .take_while(|k| self.inputs.contains_key(&format!("f{k}.features")))
            .count()
    }

    fn input(&self, k: usize, name: &str) -> Result<&[f32], String> {
        self.inputs
            .get(&format!("f{k}.{name}"))
            .map(|t| &t.f32[..])
            .ok_or_else(|| format!("planning_inputs lacks `f{k}.{name}`"))
    }

    fn want(&self, k: usize, name: &str) -> Result<&[f32], String> {
        self.expected
            .get(&format!("f{k}.{name}"))
            .map(|t| &t.f32[..])
            .ok_or_else(|| format!("planning_expected lacks `f{k}.{name}`"))
    }

    /// Frame `k`'s planner inputs (views into the fixture) and the ego speed.
    pub fn frame(&self, k: usize) -> Result<(PlanningInputs<'_>, f32), String> {
        let tp = self.input(k, "target_point")?;
        if tp.len() != 2 {
            return Err(format!("f{k}.target_point has {} values", tp.len()));
        }
        let x = PlanningInputs {
            features: self.input(k, "features")?,
            projection: self.input(k, "projection")?,
            det_layer_feat: self.input(k, "det.layer_feat")?,
            det_layer_embed: self.input(k, "det.layer_embed")?,
            map_layer_feat: self.input(k, "map.layer_feat")?,
            map_layer_embed: self.input(k, "map.layer_embed")?,
            det_boxes: self.input(k, "det.boxes")?,
            det_cls: self.input(k, "det.cls")?,
            det_score: self.input(k, "det.score")?,
            motion_traj_5hz: self.input(k, "motion.traj_5hz")?,
            map_final_feat: self.input(k, "map.final_feat")?,
            map_final_embed: self.input(k, "map.final_embed")?,
            map_score: self.input(k, "map.score")?,
            command: self.input(k, "command")?,
            target_point: [tp[0], tp[1]],
        };
        Ok((x, self.input(k, "speed")?[0]))
    }
}

fn float_row(name: String, got: &[f32], want: &[f32]) -> Result<Row, String> {
    if got.len() != want.len() {
        return Err(format!(
            "{name}: Rust has {} values, expected {}",
            got.len(),
            want.len()
        ));
    }
    let max_ref = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let max_abs = got.iter().zip(want).fold(0.0f32, |m, (a, b)| {
        let e = (a - b).abs();
        if e.is_nan() { f32::INFINITY } else { m.max(e) }
    });
    Ok(Row {
        name,
        max_abs,
        max_ref,
        permuted: Vec::new(),
        exact: false,
    })
}

fn exact_row(name: String, got: &[f32], want: &[f32]) -> Result<Row, String> {
    let mut r = float_row(name, got, want)?;
    r.exact = true;
    Ok(r)
}

/// Runs every planning frame through `planner` (and a fresh PID) and compares: paths, path
/// scores, final path features/embeddings, agent corners/embeddings/selection, the last
/// longitudinal block's reference points, displacements and their scores, the selected path and
/// anchor, `all_collide`, `stopped`, the per-profile collisions, the rescored logits, the
/// trajectory, the displacement and the control command. Rows are named `plan.f{k}.{name}`.
pub fn run_planning_parity(
    cfg: &Config,
    planner: &mut Planner,
    fx: &PlanningFixtures,
) -> Result<Vec<Row>, String> {
    let frames = fx.frames();
    if frames == 0 {
        return Err("planning_inputs.safetensors holds no frame (`f0.features`)".into());
    }
    let mut buf = PlanningBuffers::new(planner.dims());
    let mut pid = PidController::new(&cfg.planning.pid);
    let kb = cfg.planning.long_blocks;
    let mut rows = Vec::new();
    for k in 0..frames {
        let (x, speed) = fx.frame(k)?;
        let sel = planner
            .forward(&x, &mut buf.view())
            .map_err(|e| e.to_string())?;
        let ctrl = pid.step(&buf.displacement, &buf.path, speed);
        let n = |s: &str| format!("plan.f{k}.{s}");
        let floats: [(&str, &str, &[f32]); 12] = [
            ("path.paths", "path.paths", &buf.paths),
            ("path.scores", "path.scores", &buf.path_scores),
            (
                "path.final_feat",
                "path.final_feat",
                planner.drive_path().final_feat(),
            ),
            (
                "path.final_embed",
                "path.final_embed",
                planner.drive_path().final_embed(),
            ),
            (
                "agents.corners",
                "dbg.agents.corners",
                planner.agents().corners(),
            ),
            ("agents.embed", "agents.embed", planner.agents().embed()),
            ("long.points(last)", "", planner.longitudinal().points()),
            (
                "long.displacements",
                "long.displacements",
                &buf.displacements,
            ),
            ("long.scores", "long.scores", &buf.long_scores),
            ("select.rescored", "select.rescored", &buf.rescored),
            ("select.trajectory", "select.trajectory", &buf.trajectory),
            (
                "select.displacement",
                "select.displacement",
                &buf.displacement,
            ),
        ];
        let last_points = format!("dbg.l{}.points", kb - 1);
        for (name, key, got) in floats {
            let key = if key.is_empty() { &last_points } else { key };
            rows.push(float_row(n(name), got, fx.want(k, key)?)?);
        }
        let control = [ctrl.throttle, ctrl.brake, ctrl.steer, ctrl.desired_speed];
        rows.push(float_row(n("control"), &control, fx.want(k, "control")?)?);
        let agents: Vec<f32> = planner
            .agents()
            .selected()
            .iter()
            .map(|&v| v as f32)
            .collect();
        rows.push(exact_row(
            n("agents.index"),
            &agents,
            fx.want(k, "dbg.agents.index")?,
        )?);
        let collide: Vec<f32> = planner
            .selection()
            .collisions()
            .iter()
            .map(|&c| f32::from(u8::from(c)))
            .collect();
        rows.push(exact_row(
            n("select.collide"),
            &collide,
            fx.want(k, "dbg.select.collide")?,
        )?);
        for (name, got) in [
            ("select.path_index", sel.path_index as f32),
            ("select.anchor_index", sel.anchor_index as f32),
            ("select.all_collide", f32::from(u8::from(sel.all_collide))),
            ("select.stopped", f32::from(u8::from(sel.stopped))),
        ] {
            rows.push(exact_row(n(name), &[got], fx.want(k, name)?)?);
        }
    }
    Ok(rows)
}
