//! What the planner saw and chose in one frame ([`FrameScene`]), built from the recorded
//! payloads, and its two renderings: Foxglove's well-known `foxglove.SceneUpdate` (JSON) for
//! the scene channel, and the bird's-eye SVG of `aligndrive view` ([`crate::bev`]).
//!
//! Coordinates are the ego (lidar) frame of the frame's capture: x right, y forward, metres.

use aligndrive_contracts::TensorLayout;
use aligndrive_contracts::layout::{features as f, paths as p, plan as pl};
use aligndrive_contracts::messages::ControlCommand;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::RecordError;

/// The MCAP topic of the scene summary `aligndrive view` reads.
pub const FRAME_SCENE_TOPIC: &str = "/aligndrive/frame_scene";
/// The MCAP topic of the Foxglove scene.
pub const FOXGLOVE_TOPIC: &str = "/scene";
/// Schema name of the Foxglove scene (a Foxglove well-known schema).
pub const FOXGLOVE_SCHEMA: &str = "foxglove.SceneUpdate";

/// One perceived agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Agent {
    /// Box centre x, y, z (m).
    pub center: [f32; 3],
    /// Width, length, height (m).
    pub size: [f32; 3],
    /// Heading (rad, in the ego frame).
    pub yaw: f32,
    /// Class index (argmax of `det.cls`).
    pub class: usize,
    /// Detection score (`det.score`).
    pub score: f32,
    /// Forecast positions: the centre plus the running sum of `det.traj`'s steps (2 Hz).
    pub forecast: Vec<[f32; 2]>,
}

/// One map polyline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapLine {
    /// Class index (argmax of `map.cls`).
    pub class: usize,
    /// Score (`map.score`).
    pub score: f32,
    /// Points.
    pub points: Vec<[f32; 2]>,
}

/// One longitudinal candidate of the chosen path: distance along the path over time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpeedProfile {
    /// Distance (m) at each 0.2 s step.
    pub distances: Vec<f32>,
    /// Whether the selection found it colliding.
    pub collides: bool,
    /// First colliding step (hard rule), if any.
    pub first_collision: Option<usize>,
}

/// One frame as the planner saw it and chose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameScene {
    /// Camera frame id.
    pub frame_id: u64,
    /// Publish time of the plan (ns, CLOCK_MONOTONIC).
    pub time_ns: u64,
    /// Ego pose at capture: x, y, yaw, speed (world).
    pub ego: [f32; 4],
    /// Perceived agents with a score of at least [`AGENT_MIN_SCORE`].
    pub agents: Vec<Agent>,
    /// Map polylines with a score of at least [`MAP_MIN_SCORE`].
    pub map: Vec<MapLine>,
    /// The drive paths (`path.abs`) with their softmax scores.
    pub paths: Vec<(f32, Vec<[f32; 2]>)>,
    /// The chosen path (`mode`).
    pub chosen_path: usize,
    /// The selected candidate (`candidate`).
    pub candidate: usize,
    /// The final waypoints (`waypoints`).
    pub waypoints: Vec<[f32; 2]>,
    /// The chosen path's candidates as speed profiles.
    pub profiles: Vec<SpeedProfile>,
    /// Step of a profile (s).
    pub step_s: f32,
    /// The last command control sent for this plan, if recorded.
    pub command: Option<[f32; 5]>,
    /// Its control mode code.
    pub command_mode: u32,
}

/// Agents below this score are left out of the scene.
pub const AGENT_MIN_SCORE: f32 = 0.3;
/// Map polylines below this score are left out of the scene.
pub const MAP_MIN_SCORE: f32 = 0.3;

fn points(v: &[f32]) -> Vec<[f32; 2]> {
    v.chunks_exact(2).map(|c| [c[0], c[1]]).collect()
}

fn argmax(v: &[f32]) -> usize {
    v.iter()
        .enumerate()
        .fold(
            (0, f32::NEG_INFINITY),
            |b, (i, x)| if *x > b.1 { (i, *x) } else { b },
        )
        .0
}

fn layout_err(e: aligndrive_contracts::LayoutError) -> RecordError {
    RecordError::Layout {
        topic: "scene",
        detail: e.to_string(),
    }
}

/// The agents and map polylines of a features payload (`fl`): boxes, classes, scores and
/// forecasts above [`AGENT_MIN_SCORE`] / [`MAP_MIN_SCORE`].
pub fn perceived(fl: &TensorLayout, fx: &[f32]) -> Result<(Vec<Agent>, Vec<MapLine>), RecordError> {
    let err = layout_err;
    let mut agents = Vec::new();
    let mut map = Vec::new();
    let boxes = fl.tensor(fx, f::DET_BOXES).map_err(err)?;
    let score = fl.tensor(fx, f::DET_SCORE).map_err(err)?;
    let cls = fl.tensor(fx, f::DET_CLS).map_err(err)?;
    let traj = fl.tensor(fx, f::DET_TRAJ).map_err(err)?;
    let n = score.len().max(1);
    let (bw, cw, tw) = (boxes.len() / n, cls.len() / n, traj.len() / n);
    for i in 0..score.len() {
        if score[i] < AGENT_MIN_SCORE {
            continue;
        }
        let b = &boxes[i * bw..(i + 1) * bw];
        let mut at = [b[0], b[1]];
        let forecast = traj[i * tw..(i + 1) * tw]
            .chunks_exact(2)
            .map(|d| {
                at = [at[0] + d[0], at[1] + d[1]];
                at
            })
            .collect();
        agents.push(Agent {
            center: [b[0], b[1], b[2]],
            size: [b[3], b[4], b[5]],
            yaw: b[6],
            class: argmax(&cls[i * cw..(i + 1) * cw]),
            score: score[i],
            forecast,
        });
    }
    let anchor = fl.tensor(fx, f::MAP_ANCHOR).map_err(err)?;
    let ms = fl.tensor(fx, f::MAP_SCORE).map_err(err)?;
    let mc = fl.tensor(fx, f::MAP_CLS).map_err(err)?;
    let n = ms.len().max(1);
    let (aw, cw) = (anchor.len() / n, mc.len() / n);
    for i in 0..ms.len() {
        if ms[i] >= MAP_MIN_SCORE {
            map.push(MapLine {
                class: argmax(&mc[i * cw..(i + 1) * cw]),
                score: ms[i],
                points: points(&anchor[i * aw..(i + 1) * aw]),
            });
        }
    }
    Ok((agents, map))
}

fn index(v: f32, n: usize) -> usize {
    if v.is_finite() && v >= 0.0 && (v as usize) < n {
        v as usize
    } else {
        0
    }
}

impl FrameScene {
    /// Builds the scene of a frame from its agents and map ([`perceived`]; `None` when not at
    /// hand), its paths and plan payloads, and the command that followed.
    #[allow(clippy::too_many_arguments)]
    pub fn build(
        frame_id: u64,
        time_ns: u64,
        ego: [f32; 4],
        features: Option<(Vec<Agent>, Vec<MapLine>)>,
        paths: (&TensorLayout, &[f32]),
        plan: (&TensorLayout, &[f32]),
        step_s: f32,
        command: Option<&ControlCommand>,
    ) -> Result<Self, RecordError> {
        let (agents, map) = features.unwrap_or_default();
        let err = layout_err;
        let (ptl, ptx) = paths;
        let abs = ptl.tensor(ptx, p::PATH_ABS).map_err(err)?;
        let logits = ptl.tensor(ptx, p::PATH_LOGITS).map_err(err)?;
        let m = logits.len().max(1);
        let mx = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let exp: Vec<f32> = logits.iter().map(|l| (l - mx).exp()).collect();
        let sum: f32 = exp.iter().sum();
        let pw = abs.len() / m;
        let path_list = (0..logits.len())
            .map(|k| (exp[k] / sum, points(&abs[k * pw..(k + 1) * pw])))
            .collect();
        let (ol, ox) = plan;
        let t1 = |name| ol.tensor(ox, name).map(|t| t[0]).map_err(err);
        let chosen_path = index(t1(pl::MODE)?, logits.len());
        let distances = ol.tensor(ox, "long.distances").map_err(err)?;
        let collides = ol.tensor(ox, pl::COLLIDES).map_err(err)?;
        let first = ol.tensor(ox, "first_collision_hard").map_err(err)?;
        let c = collides.len().max(1);
        let candidate = index(t1(pl::CANDIDATE)?, c);
        let steps = distances.len() / (m * c).max(1);
        let profiles = (0..collides.len())
            .map(|k| {
                let at = (chosen_path * c + k) * steps;
                SpeedProfile {
                    distances: distances[at..at + steps].to_vec(),
                    collides: collides[k] > 0.5,
                    first_collision: (first[k] >= 0.0 && (first[k] as usize) < steps)
                        .then_some(first[k] as usize),
                }
            })
            .collect();
        Ok(Self {
            frame_id,
            time_ns,
            ego,
            agents,
            map,
            paths: path_list,
            chosen_path,
            candidate,
            waypoints: points(ol.tensor(ox, pl::WAYPOINTS).map_err(err)?),
            profiles,
            step_s,
            command: command.map(|c| [c.steer, c.throttle, c.brake, c.accel, c.target_speed]),
            command_mode: command.map_or(0, |c| c.mode),
        })
    }

    /// Sets the command that followed the plan.
    pub fn set_command(&mut self, c: &ControlCommand) {
        self.command = Some([c.steer, c.throttle, c.brake, c.accel, c.target_speed]);
        self.command_mode = c.mode;
    }

    /// The scene as a `foxglove.SceneUpdate` message (JSON), in frame `ego`: agents as cubes
    /// with a class/score label, map polylines, the six drive paths (shaded by score), the
    /// chosen path, the waypoints of the selected candidate, and the command as text.
    pub fn to_foxglove(&self) -> Value {
        let ts =
            json!({ "sec": self.time_ns / 1_000_000_000, "nsec": self.time_ns % 1_000_000_000 });
        let pose = |x: f32, y: f32, z: f32, yaw: f32| {
            json!({
                "position": { "x": x, "y": y, "z": z },
                "orientation": { "x": 0.0, "y": 0.0, "z": (yaw / 2.0).sin(), "w": (yaw / 2.0).cos() },
            })
        };
        let color = |r: f32, g: f32, b: f32, a: f32| json!({ "r": r, "g": g, "b": b, "a": a });
        let line = |pts: &[[f32; 2]], thickness: f32, c: Value| {
            json!({
                "type": 0,
                "pose": pose(0.0, 0.0, 0.0, 0.0),
                "thickness": thickness,
                "scale_invariant": false,
                "points": pts.iter().map(|p| json!({ "x": p[0], "y": p[1], "z": 0.0 })).collect::<Vec<_>>(),
                "color": c,
                "colors": [],
                "indices": [],
            })
        };
        let entity = |id: &str, cubes: Vec<Value>, lines: Vec<Value>, texts: Vec<Value>| {
            json!({
                "timestamp": ts, "frame_id": "ego", "id": id,
                "lifetime": { "sec": 0, "nsec": 0 }, "frame_locked": false,
                "metadata": [{ "key": "frame_id", "value": self.frame_id.to_string() }],
                "arrows": [], "cubes": cubes, "spheres": [], "cylinders": [], "lines": lines,
                "triangles": [], "texts": texts, "models": [],
            })
        };
        let text = |x: f32, y: f32, s: String| {
            json!({
                "pose": pose(x, y, 2.0, 0.0), "billboard": true, "font_size": 12.0,
                "scale_invariant": true, "color": color(1.0, 1.0, 1.0, 1.0), "text": s,
            })
        };
        let cubes = self
            .agents
            .iter()
            .map(|a| {
                json!({
                    "pose": pose(a.center[0], a.center[1], a.center[2], a.yaw),
                    "size": { "x": a.size[0], "y": a.size[1], "z": a.size[2] },
                    "color": color(1.0, 0.5, 0.0, 0.3 + 0.7 * a.score),
                })
            })
            .collect();
        let labels = self
            .agents
            .iter()
            .map(|a| {
                text(
                    a.center[0],
                    a.center[1],
                    format!("class {} {:.2}", a.class, a.score),
                )
            })
            .collect();
        let forecasts = self
            .agents
            .iter()
            .map(|a| line(&a.forecast, 0.1, color(1.0, 0.5, 0.0, 0.6)))
            .collect();
        let map = self
            .map
            .iter()
            .map(|m| line(&m.points, 0.15, color(0.6, 0.6, 0.7, 1.0)))
            .collect();
        let paths = self
            .paths
            .iter()
            .map(|(s, pts)| line(pts, 0.2, color(0.2, 0.6, 1.0, 0.15 + 0.85 * s)))
            .collect();
        let mut chosen = Vec::new();
        if let Some((_, pts)) = self.paths.get(self.chosen_path) {
            chosen.push(line(pts, 0.4, color(0.0, 1.0, 0.3, 1.0)));
        }
        chosen.push(line(&self.waypoints, 0.3, color(1.0, 0.0, 0.8, 1.0)));
        let cmd = match self.command {
            Some(c) => format!(
                "frame {} path {} candidate {}: steer {:+.2} throttle {:.2} brake {:.2} accel {:+.2} target {:.1} m/s (mode {})",
                self.frame_id,
                self.chosen_path,
                self.candidate,
                c[0],
                c[1],
                c[2],
                c[3],
                c[4],
                self.command_mode
            ),
            None => format!(
                "frame {} path {} candidate {}: no command recorded",
                self.frame_id, self.chosen_path, self.candidate
            ),
        };
        json!({
            "deletions": [],
            "entities": [
                entity("agents", cubes, forecasts, labels),
                entity("map", vec![], map, vec![]),
                entity("drive_paths", vec![], paths, vec![]),
                entity("plan", vec![], chosen, vec![text(0.0, -3.0, cmd)]),
                entity("ego", vec![json!({
                    "pose": pose(0.0, 0.0, 0.8, std::f32::consts::FRAC_PI_2),
                    "size": { "x": 4.0, "y": 1.8, "z": 1.6 },
                    "color": color(0.2, 1.0, 0.2, 0.8),
                })], vec![], vec![]),
            ],
        })
    }
}

/// A JSON Schema of the `foxglove.SceneUpdate` fields the scene channel uses (written for
/// this recorder from Foxglove's published message definition; Foxglove picks the renderer by
/// the schema name).
pub fn foxglove_schema() -> Value {
    let num = json!({ "type": "number" });
    let vec3 = json!({ "type": "object", "properties": { "x": num, "y": num, "z": num } });
    let quat =
        json!({ "type": "object", "properties": { "x": num, "y": num, "z": num, "w": num } });
    let pose = json!({ "type": "object", "properties": { "position": vec3, "orientation": quat } });
    let color =
        json!({ "type": "object", "properties": { "r": num, "g": num, "b": num, "a": num } });
    let time = json!({ "type": "object", "properties": { "sec": { "type": "integer" }, "nsec": { "type": "integer" } } });
    let arr = |items: Value| json!({ "type": "array", "items": items });
    let cube =
        json!({ "type": "object", "properties": { "pose": pose, "size": vec3, "color": color } });
    let line = json!({ "type": "object", "properties": {
        "type": { "type": "integer", "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST" },
        "pose": pose, "thickness": num, "scale_invariant": { "type": "boolean" },
        "points": arr(vec3.clone()), "color": color, "colors": arr(color.clone()),
        "indices": arr(json!({ "type": "integer" })) } });
    let text = json!({ "type": "object", "properties": {
        "pose": pose, "billboard": { "type": "boolean" }, "font_size": num,
        "scale_invariant": { "type": "boolean" }, "color": color, "text": { "type": "string" } } });
    let kv = json!({ "type": "object", "properties": { "key": { "type": "string" }, "value": { "type": "string" } } });
    let entity = json!({ "type": "object", "properties": {
        "timestamp": time, "frame_id": { "type": "string" }, "id": { "type": "string" },
        "lifetime": time, "frame_locked": { "type": "boolean" }, "metadata": arr(kv),
        "arrows": arr(json!({})), "cubes": arr(cube), "spheres": arr(json!({})),
        "cylinders": arr(json!({})), "lines": arr(line), "triangles": arr(json!({})),
        "texts": arr(text), "models": arr(json!({})) } });
    json!({
        "title": FOXGLOVE_SCHEMA,
        "description": "An update to the entities displayed in a 3D scene",
        "$comment": "the subset of foxglove.SceneUpdate written by aligndrive record",
        "type": "object",
        "properties": {
            "deletions": arr(json!({ "type": "object" })),
            "entities": arr(entity),
        },
    })
}

/// The schema of the frame-scene channel (our own: the [`FrameScene`] fields).
pub fn frame_scene_schema() -> Value {
    json!({
        "title": "aligndrive.FrameScene",
        "description": "what the planner saw and chose in one frame (ego frame: x right, y forward, m)",
        "type": "object",
        "required": ["frame_id", "agents", "map", "paths", "chosen_path", "candidate", "waypoints", "profiles"],
    })
}
