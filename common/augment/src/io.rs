//! The safetensors layout of ground-truth and augmented frames (docs/augmentation.md).
//!
//! Every tensor's first dimension is the frame count F. Required input tensors:
//!
//! | name          | shape       | dtype     | meaning                                        |
//! |---------------|-------------|-----------|------------------------------------------------|
//! | `ego_traj`    | `[F, T+1, 2]` | F32       | ego (x, y) at t = 0..=T, lidar frame           |
//! | `ego_disp`    | `[F, T]`      | F32       | displacement along the drive path per step (m) |
//! | `drive_path`  | `[F, P, 2]`   | F32       | GT drive path polyline, P >= 1                 |
//! | `agents`      | `[F, A, 7]`   | F32       | x, y, w, l, yaw, vx, vy at t = 0               |
//! | `agent_conf`  | `[F, A]`      | F32       | detection confidence                           |
//! | `agent_valid` | `[F, A]`      | U8 / BOOL | 1 = real agent, 0 = padding                    |
//!
//! Optional: `frame_id` `[F]` I64 or U64 (seeds each frame; default the row index). Any other
//! tensor is copied to the output untouched. The output adds the `aug_*` record tensors
//! written by [`encode_augmented`].

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensorError, SafeTensors};

use crate::augment::AugmentedFrame;
use crate::error::{AugmentError, EncodeError};
use crate::frame::{Agent, GtFrame};
use crate::geometry::{AgentBox, Plane, Vec2};

/// Names of the tensors this crate reads or writes; anything else is passed through.
pub const KNOWN_TENSORS: [&str; 7] = [
    "ego_traj",
    "ego_disp",
    "drive_path",
    "agents",
    "agent_conf",
    "agent_valid",
    "frame_id",
];

/// A tensor copied through verbatim.
#[derive(Debug, Clone, PartialEq)]
pub struct RawTensor {
    /// Name.
    pub name: String,
    /// Dtype.
    pub dtype: Dtype,
    /// Shape.
    pub shape: Vec<usize>,
    /// Little-endian bytes.
    pub data: Vec<u8>,
}

/// The decoded content of a frame file.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameFile {
    /// The frames, in file order.
    pub frames: Vec<GtFrame>,
    /// Future steps T (from `ego_disp`).
    pub steps: usize,
    /// Tensors this crate does not interpret.
    pub extras: Vec<RawTensor>,
}

/// Reads and decodes a frame file.
pub fn read_frames(path: &Path) -> Result<FrameFile, AugmentError> {
    let bytes = std::fs::read(path).map_err(|source| AugmentError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    decode_frames(&bytes, path)
}

fn f32s(data: &[u8]) -> Vec<f32> {
    data.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// Decodes a frame file's bytes; `path` only names the file in errors.
pub fn decode_frames(bytes: &[u8], path: &Path) -> Result<FrameFile, AugmentError> {
    let st = SafeTensors::deserialize(bytes).map_err(|source| AugmentError::Parse {
        path: path.to_path_buf(),
        source,
    })?;
    if st.names().contains(&"aug_status") {
        return Err(AugmentError::AlreadyAugmented {
            path: path.to_path_buf(),
        });
    }
    let get = |name: &'static str, expected: &'static str| {
        st.tensor(name).map_err(|_| AugmentError::MissingTensor {
            path: path.to_path_buf(),
            name,
            expected,
        })
    };
    let dtype_err =
        |name: &'static str, expected: &'static str, found: Dtype| AugmentError::Dtype {
            path: path.to_path_buf(),
            name,
            expected,
            found: format!("{found:?}"),
        };
    let shape_err = |name: &'static str, expected: String, found: &[usize]| AugmentError::Shape {
        path: path.to_path_buf(),
        name,
        expected,
        found: found.to_vec(),
    };
    let float =
        |name: &'static str, expected: &'static str| -> Result<TensorView<'_>, AugmentError> {
            let t = get(name, expected)?;
            if t.dtype() != Dtype::F32 {
                return Err(dtype_err(name, "F32", t.dtype()));
            }
            Ok(t)
        };

    let disp = float("ego_disp", "[F, T] F32")?;
    let &[n, steps] = disp.shape() else {
        return Err(shape_err("ego_disp", "[F, T]".into(), disp.shape()));
    };
    if steps == 0 {
        return Err(shape_err(
            "ego_disp",
            "[F, T] with T >= 1".into(),
            disp.shape(),
        ));
    }
    let traj = float("ego_traj", "[F, T+1, 2] F32")?;
    if traj.shape() != [n, steps + 1, 2] {
        return Err(shape_err(
            "ego_traj",
            format!("[F={n}, T+1={}, 2] (F and T from ego_disp)", steps + 1),
            traj.shape(),
        ));
    }
    let path_t = float("drive_path", "[F, P, 2] F32")?;
    let p = match path_t.shape() {
        &[f, p, 2] if f == n && p >= 1 => p,
        s => return Err(shape_err("drive_path", format!("[F={n}, P>=1, 2]"), s)),
    };
    let agents_t = float("agents", "[F, A, 7] F32 (x, y, w, l, yaw, vx, vy)")?;
    let a = match agents_t.shape() {
        &[f, a, 7] if f == n => a,
        s => {
            return Err(shape_err(
                "agents",
                format!("[F={n}, A, 7] (x, y, w, l, yaw, vx, vy)"),
                s,
            ));
        }
    };
    let conf_t = float("agent_conf", "[F, A] F32")?;
    if conf_t.shape() != [n, a] {
        return Err(shape_err(
            "agent_conf",
            format!("[F={n}, A={a}] (A from agents)"),
            conf_t.shape(),
        ));
    }
    let valid_t = get("agent_valid", "[F, A] U8 or BOOL")?;
    if !matches!(valid_t.dtype(), Dtype::U8 | Dtype::BOOL) {
        return Err(dtype_err("agent_valid", "U8 or BOOL", valid_t.dtype()));
    }
    if valid_t.shape() != [n, a] {
        return Err(shape_err(
            "agent_valid",
            format!("[F={n}, A={a}] (A from agents)"),
            valid_t.shape(),
        ));
    }
    let ids: Vec<u64> = match st.tensor("frame_id") {
        Err(_) => (0..n as u64).collect(),
        Ok(t) => {
            if !matches!(t.dtype(), Dtype::I64 | Dtype::U64) {
                return Err(dtype_err("frame_id", "I64 or U64", t.dtype()));
            }
            if t.shape() != [n] {
                return Err(shape_err("frame_id", format!("[F={n}]"), t.shape()));
            }
            t.data()
                .chunks_exact(8)
                .map(|c| u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect()
        }
    };

    let (disp, traj, path_v) = (f32s(disp.data()), f32s(traj.data()), f32s(path_t.data()));
    let (agents_v, conf, valid) = (f32s(agents_t.data()), f32s(conf_t.data()), valid_t.data());
    let pt = |v: &[f32], i: usize| Vec2::new(v[2 * i], v[2 * i + 1]);
    let frames = (0..n)
        .map(|f| GtFrame {
            frame_id: ids[f],
            ego_traj: (0..=steps)
                .map(|t| pt(&traj, f * (steps + 1) + t))
                .collect(),
            ego_disp: disp[f * steps..(f + 1) * steps].to_vec(),
            drive_path: (0..p).map(|i| pt(&path_v, f * p + i)).collect(),
            agents: (0..a)
                .map(|j| {
                    let r = &agents_v[(f * a + j) * 7..(f * a + j + 1) * 7];
                    Agent {
                        bbox: AgentBox {
                            center: Vec2::new(r[0], r[1]),
                            width: r[2],
                            length: r[3],
                            yaw: r[4],
                        },
                        velocity: Vec2::new(r[5], r[6]),
                        confidence: conf[f * a + j],
                        valid: valid[f * a + j] != 0,
                    }
                })
                .collect(),
        })
        .collect();
    let extras = st
        .iter()
        .filter(|(name, _)| !KNOWN_TENSORS.contains(name))
        .map(|(name, t)| RawTensor {
            name: name.to_string(),
            dtype: t.dtype(),
            shape: t.shape().to_vec(),
            data: t.data().to_vec(),
        })
        .collect();
    Ok(FrameFile {
        frames,
        steps,
        extras,
    })
}

fn le_f32(v: impl IntoIterator<Item = f32>) -> Vec<u8> {
    v.into_iter().flat_map(f32::to_le_bytes).collect()
}

fn le_i64(v: impl IntoIterator<Item = i64>) -> Vec<u8> {
    v.into_iter().flat_map(i64::to_le_bytes).collect()
}

/// Owned tensors, encoded as one safetensors buffer.
struct Owned(Vec<(String, Dtype, Vec<usize>, Vec<u8>)>);

impl Owned {
    fn push(&mut self, name: &str, dtype: Dtype, shape: Vec<usize>, data: Vec<u8>) {
        self.0.push((name.to_string(), dtype, shape, data));
    }

    fn encode(
        &self,
        metadata: Option<HashMap<String, String>>,
    ) -> Result<Vec<u8>, SafeTensorError> {
        let views = self
            .0
            .iter()
            .map(|(name, dtype, shape, data)| {
                Ok((name.clone(), TensorView::new(*dtype, shape.clone(), data)?))
            })
            .collect::<Result<Vec<_>, SafeTensorError>>()?;
        safetensors::serialize(views, metadata)
    }
}

/// The six ground-truth tensors plus `frame_id`. All frames must share T and A (checked by
/// the caller); drive paths are padded to the longest by repeating their last point.
fn ground_truth_tensors(frames: &[&GtFrame], steps: usize) -> Owned {
    let n = frames.len();
    let a = frames.first().map_or(0, |f| f.agents.len());
    let p = frames
        .iter()
        .map(|f| f.drive_path.len())
        .max()
        .unwrap_or(1)
        .max(1);
    let mut out = Owned(Vec::new());
    out.push(
        "ego_traj",
        Dtype::F32,
        vec![n, steps + 1, 2],
        le_f32(
            frames
                .iter()
                .flat_map(|f| f.ego_traj.iter().flat_map(|q| [q.x, q.y])),
        ),
    );
    out.push(
        "ego_disp",
        Dtype::F32,
        vec![n, steps],
        le_f32(frames.iter().flat_map(|f| f.ego_disp.iter().copied())),
    );
    out.push(
        "drive_path",
        Dtype::F32,
        vec![n, p, 2],
        le_f32(frames.iter().flat_map(|f| {
            let last = f.drive_path.last().copied().unwrap_or(Vec2::ZERO);
            (0..p).flat_map(move |i| {
                let q = f.drive_path.get(i).copied().unwrap_or(last);
                [q.x, q.y]
            })
        })),
    );
    out.push(
        "agents",
        Dtype::F32,
        vec![n, a, 7],
        le_f32(
            frames
                .iter()
                .flat_map(|f| f.agents.iter().flat_map(Agent::to_row)),
        ),
    );
    out.push(
        "agent_conf",
        Dtype::F32,
        vec![n, a],
        le_f32(
            frames
                .iter()
                .flat_map(|f| f.agents.iter().map(|g| g.confidence)),
        ),
    );
    out.push(
        "agent_valid",
        Dtype::U8,
        vec![n, a],
        frames
            .iter()
            .flat_map(|f| f.agents.iter().map(|g| u8::from(g.valid)))
            .collect(),
    );
    out.push(
        "frame_id",
        Dtype::I64,
        vec![n],
        le_i64(frames.iter().map(|f| f.frame_id as i64)),
    );
    out
}

/// Frames of one file must share T and A.
fn check_uniform(frames: &[&GtFrame], steps: usize) -> Result<(), EncodeError> {
    let agents = frames.first().map_or(0, |f| f.agents.len());
    for (row, f) in frames.iter().enumerate() {
        if f.ego_disp.len() != steps || f.ego_traj.len() != steps + 1 || f.agents.len() != agents {
            return Err(EncodeError::Ragged {
                row,
                steps: f.ego_disp.len(),
                agents: f.agents.len(),
                expected_steps: steps,
                expected_agents: agents,
            });
        }
    }
    Ok(())
}

/// Encodes ground-truth frames (e.g. from [`crate::synth`]) in the input layout.
pub fn encode_ground_truth(frames: &[GtFrame]) -> Result<Vec<u8>, EncodeError> {
    let refs: Vec<&GtFrame> = frames.iter().collect();
    let steps = frames.first().map_or(0, GtFrame::steps);
    check_uniform(&refs, steps)?;
    Ok(ground_truth_tensors(&refs, steps).encode(None)?)
}

/// The paper's insertion of a frame, if any.
fn ins(f: &AugmentedFrame) -> Option<&crate::Insertion> {
    f.outcome.insertion()
}

/// The official insertion of a frame, if any.
fn off(f: &AugmentedFrame) -> Option<&crate::OfficialInsertion> {
    f.outcome.official()
}

/// The 2 Hz branch's record (see [`encode_augmented`]).
fn push_2hz(out: &mut Owned, frames: &[AugmentedFrame], steps_2hz: usize) {
    let n = frames.len();
    fn two(f: &AugmentedFrame) -> Option<&crate::official::two_hz::TwoHzPlan> {
        off(f).map(|o| &o.two_hz)
    }
    let flags = |kept: fn(&crate::official::two_hz::TwoHzPlan) -> bool| -> Vec<u8> {
        frames
            .iter()
            .map(|f| two(f).map_or(0, |t| u8::from(kept(t))))
            .collect()
    };
    out.push(
        "aug_2hz_geometry",
        Dtype::U8,
        vec![n],
        frames
            .iter()
            .map(|f| two(f).map_or(0, |t| t.car.geometry.code()))
            .collect(),
    );
    out.push(
        "aug_2hz_agent",
        Dtype::F32,
        vec![n, 7],
        le_f32(frames.iter().flat_map(|f| {
            match two(f) {
                Some(t) => t
                    .car
                    .as_agent(0.0, crate::official::two_hz::STEP_2HZ_S)
                    .to_row(),
                None => [0.0; 7],
            }
        })),
    );
    for (name, scalar) in [
        (
            "aug_2hz_safe_distance_m",
            (|t| t.targets.safe.distance_m) as fn(&crate::official::two_hz::TwoHzPlan) -> f32,
        ),
        ("aug_2hz_min_distance_m", |t| {
            t.targets.proximity.min_distance_m
        }),
    ] {
        out.push(
            name,
            Dtype::F32,
            vec![n],
            le_f32(frames.iter().map(|f| two(f).map_or(0.0, scalar))),
        );
    }
    out.push(
        "aug_2hz_defensive_kept",
        Dtype::U8,
        vec![n],
        flags(|t| t.targets.defensive.kept),
    );
    out.push(
        "aug_2hz_aggressive_kept",
        Dtype::U8,
        vec![n],
        flags(|t| t.targets.aggressive.kept),
    );
    type Track = fn(&crate::official::two_hz::TwoHzPlan) -> &[Vec2];
    let tracks: [(&str, Track); 3] = [
        ("aug_2hz_agent_traj", |t| &t.car.track),
        ("aug_2hz_defensive_traj", |t| &t.targets.defensive.traj),
        ("aug_2hz_aggressive_traj", |t| &t.targets.aggressive.traj),
    ];
    for (name, track) in tracks {
        out.push(
            name,
            Dtype::F32,
            vec![n, steps_2hz + 1, 2],
            le_f32(frames.iter().flat_map(|f| {
                let mut pts = vec![0.0f32; 2 * (steps_2hz + 1)];
                let src: Vec<Vec2> = match two(f) {
                    Some(t) => track(t).to_vec(),
                    // Not official: the 2 Hz ego of the labels for the targets, zeros for the car.
                    None if name != "aug_2hz_agent_traj" => {
                        crate::official::resample_5hz_to_2hz(&f.frame.ego_traj)
                    }
                    None => Vec::new(),
                };
                for (q, p) in pts.chunks_exact_mut(2).zip(&src) {
                    q.copy_from_slice(&[p.x, p.y]);
                }
                pts
            })),
        );
    }
}

/// Encodes augmented frames: the ground-truth layout (with the new labels and agents), the
/// extras, and the per-frame record:
///
/// | name             | shape       | dtype | meaning                                           |
/// |------------------|-------------|-------|---------------------------------------------------|
/// | `aug_status`     | `[F]`         | U8    | [`crate::Outcome::status_code`]                   |
/// | `aug_role`       | `[F]`         | U8    | 0 none, 1 threatening, 2 non-threatening          |
/// | `aug_slot`       | `[F]`         | I64   | agent slot replaced, -1 none                      |
/// | `aug_beta_paper` | `[F]`         | F32   | Algorithm 2's β (1 if unchanged or none)          |
/// | `aug_beta`       | `[F]`         | F32   | β applied (1 if unchanged or none)                |
/// | `aug_agent`      | `[F, 7]`      | F32   | inserted agent x, y, w, l, yaw, vx, vy (0 if none)|
/// | `aug_agent_traj` | `[F, T+1, 2]` | F32   | inserted agent centres t = 0..=T (0 if none)      |
/// | `aug_waypoint`   | `[F, 2]`      | F32   | its waypoint on the drive path (0 if none)        |
/// | `aug_arrival_s`  | `[F]`         | F32   | its arrival time at the waypoint (0 if none)      |
/// | `aug_attempts`   | `[F]`         | I32   | draws used (0 if none tried)                      |
///
/// The official algorithm fills `aug_status` (7-9), `aug_slot`, `aug_agent`,
/// `aug_agent_traj`, `aug_waypoint` (the collision point) and `aug_arrival_s` (its arrival
/// step × `step_s`), and adds (zeros or the original labels when not official):
///
/// | name                  | shape            | dtype | meaning                                    |
/// |-----------------------|------------------|-------|--------------------------------------------|
/// | `aug_geometry`        | `[F]`            | U8    | 0 none, 1 rear-side, 2 close, 3 far        |
/// | `aug_safe_distance_m` | `[F]`            | F32   | safe travel distance (m)                   |
/// | `aug_min_distance_m`  | `[F]`            | F32   | minimum same-step corner distance (m)      |
/// | `aug_aggressive_kept` | `[F]`            | U8    | the aggressive target kept the original    |
/// | `aug_aggressive_traj` | `[F, T+1, 2]`    | F32   | the aggressive target (original if none)   |
/// | `aug_agent_traj_2hz`  | `[F, 2T/5+1, 2]` | F32   | the car at 2 Hz, as the network receives it|
///
/// and the 2 Hz branch ([`crate::official::two_hz`], its own car; zeros, or the labels' 2 Hz
/// trajectory for the targets, when not official):
///
/// | name                      | shape            | dtype | meaning                                  |
/// |---------------------------|------------------|-------|------------------------------------------|
/// | `aug_2hz_geometry`        | `[F]`            | U8    | 0 none, 1 rear-side, 2 close, 3 far      |
/// | `aug_2hz_agent`           | `[F, 7]`         | F32   | its box x, y, w, l, yaw, vx, vy (`fake_bboxes_3d`) |
/// | `aug_2hz_agent_traj`      | `[F, 2T/5+1, 2]` | F32   | its centres at 2 Hz over the 2 Hz horizon |
/// | `aug_2hz_safe_distance_m` | `[F]`            | F32   | safe travel distance on the 2 Hz trajectory |
/// | `aug_2hz_min_distance_m`  | `[F]`            | F32   | minimum same-step corner distance (m)    |
/// | `aug_2hz_defensive_kept`  | `[F]`            | U8    | the defensive 2 Hz target kept the original |
/// | `aug_2hz_aggressive_kept` | `[F]`            | U8    | the official `aggressive_valid`          |
/// | `aug_2hz_defensive_traj`  | `[F, 2T/5+1, 2]` | F32   | `fake_defensive_ego_fut_trajs`           |
/// | `aug_2hz_aggressive_traj` | `[F, 2T/5+1, 2]` | F32   | `fake_aggressive_ego_fut_trajs`          |
pub fn encode_augmented(
    frames: &[AugmentedFrame],
    steps: usize,
    extras: &[RawTensor],
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>, EncodeError> {
    let refs: Vec<&GtFrame> = frames.iter().map(|f| &f.frame).collect();
    check_uniform(&refs, steps)?;
    let mut out = ground_truth_tensors(&refs, steps);
    let n = frames.len();
    out.push(
        "aug_status",
        Dtype::U8,
        vec![n],
        frames.iter().map(|f| f.outcome.status_code()).collect(),
    );
    out.push(
        "aug_role",
        Dtype::U8,
        vec![n],
        frames
            .iter()
            .map(|f| ins(f).map_or(0, |i| i.agent.plan.role.code()))
            .collect(),
    );
    out.push(
        "aug_slot",
        Dtype::I64,
        vec![n],
        le_i64(frames.iter().map(|f| ins(f).map_or(-1, |i| i.slot as i64))),
    );
    out.push(
        "aug_beta_paper",
        Dtype::F32,
        vec![n],
        le_f32(frames.iter().map(|f| ins(f).map_or(1.0, |i| i.beta_paper))),
    );
    out.push(
        "aug_beta",
        Dtype::F32,
        vec![n],
        le_f32(frames.iter().map(|f| ins(f).map_or(1.0, |i| i.beta))),
    );
    out.push(
        "aug_agent",
        Dtype::F32,
        vec![n, 7],
        le_f32(frames.iter().flat_map(|f| match (ins(f), off(f)) {
            (Some(i), _) => i.agent.as_agent(0.0).to_row(),
            (None, Some(o)) => f.frame.agents[o.slot].to_row(),
            _ => [0.0; 7],
        })),
    );
    out.push(
        "aug_agent_traj",
        Dtype::F32,
        vec![n, steps + 1, 2],
        le_f32(frames.iter().flat_map(|f| {
            let motion = match (ins(f), off(f)) {
                (Some(i), _) => Some(&i.agent.motion),
                (None, Some(o)) => Some(&o.plan.motion),
                _ => None,
            };
            match motion {
                Some(m) => m.iter().flat_map(|q| [q.x, q.y]).collect::<Vec<_>>(),
                None => vec![0.0; 2 * (steps + 1)],
            }
        })),
    );
    out.push(
        "aug_waypoint",
        Dtype::F32,
        vec![n, 2],
        le_f32(frames.iter().flat_map(|f| match (ins(f), off(f)) {
            (Some(i), _) => [i.agent.plan.waypoint.x, i.agent.plan.waypoint.y],
            (None, Some(o)) => [o.plan.car.collision_point.x, o.plan.car.collision_point.y],
            _ => [0.0; 2],
        })),
    );
    out.push(
        "aug_arrival_s",
        Dtype::F32,
        vec![n],
        le_f32(frames.iter().map(|f| match (ins(f), off(f)) {
            (Some(i), _) => i.agent.plan.arrival_s,
            (None, Some(o)) => o.plan.car.arrival_step as f32 * crate::official::STEP_S,
            _ => 0.0,
        })),
    );
    out.push(
        "aug_geometry",
        Dtype::U8,
        vec![n],
        frames
            .iter()
            .map(|f| off(f).map_or(0, |o| o.plan.car.geometry.code()))
            .collect(),
    );
    out.push(
        "aug_safe_distance_m",
        Dtype::F32,
        vec![n],
        le_f32(
            frames
                .iter()
                .map(|f| off(f).map_or(0.0, |o| o.plan.safe.distance_m)),
        ),
    );
    out.push(
        "aug_min_distance_m",
        Dtype::F32,
        vec![n],
        le_f32(
            frames
                .iter()
                .map(|f| off(f).map_or(0.0, |o| o.plan.proximity.min_distance_m)),
        ),
    );
    out.push(
        "aug_aggressive_kept",
        Dtype::U8,
        vec![n],
        frames
            .iter()
            .map(|f| off(f).map_or(0, |o| u8::from(o.plan.aggressive.kept)))
            .collect(),
    );
    out.push(
        "aug_aggressive_traj",
        Dtype::F32,
        vec![n, steps + 1, 2],
        le_f32(frames.iter().flat_map(|f| {
            let t = off(f).map_or(&f.frame.ego_traj, |o| &o.plan.aggressive.traj);
            t.iter().flat_map(|q| [q.x, q.y]).collect::<Vec<_>>()
        })),
    );
    let steps_2hz = 2 * steps / 5;
    out.push(
        "aug_agent_traj_2hz",
        Dtype::F32,
        vec![n, steps_2hz + 1, 2],
        le_f32(frames.iter().flat_map(|f| {
            match off(f) {
                Some(o) if o.plan.motion_2hz.len() == steps_2hz + 1 => o
                    .plan
                    .motion_2hz
                    .iter()
                    .flat_map(|q| [q.x, q.y])
                    .collect::<Vec<_>>(),
                _ => vec![0.0; 2 * (steps_2hz + 1)],
            }
        })),
    );
    push_2hz(&mut out, frames, steps_2hz);
    out.push(
        "aug_attempts",
        Dtype::I32,
        vec![n],
        frames
            .iter()
            .flat_map(|f| {
                let k = match &f.outcome {
                    crate::Outcome::Inserted(i) => i.attempts as i32,
                    crate::Outcome::Rejected { attempts, .. } => *attempts as i32,
                    _ => 0,
                };
                k.to_le_bytes()
            })
            .collect(),
    );
    for e in extras {
        out.push(&e.name, e.dtype, e.shape.clone(), e.data.clone());
    }
    Ok(out.encode(metadata)?)
}
