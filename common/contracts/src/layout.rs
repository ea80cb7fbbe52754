//! Named tensors inside one payload of 4-byte words (`[f32]` in shared memory).
//!
//! Producer and consumer both build the layout from the configuration; the producer declares
//! it in the header ([`TensorLayout::declare`]) and the consumer checks the declaration against
//! its own ([`TensorLayout::check`]) before reading a single element.
//!
//! Every tensor has an element type ([`Dtype`]): `f32` tensors take one word per element,
//! `u8` tensors (the native camera frames) pack four elements per word and are padded to a
//! whole word, so every tensor starts word-aligned and a corruption or a copy of a span of
//! words never straddles two tensors. `f32` tensors are read with [`TensorLayout::tensor`],
//! `u8` tensors with [`TensorLayout::tensor_u8`]; asking for the wrong type is an error.

use aligndrive_config::Config;

use crate::header::{FrameHeader, MAX_TENSORS, TensorDesc};

/// Element type of a tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Dtype {
    /// 32-bit float, one word per element.
    F32,
    /// Byte, four elements per word (camera pixels).
    U8,
}

impl Dtype {
    /// The code declared in [`TensorDesc::dtype`].
    pub fn code(self) -> u32 {
        match self {
            Dtype::F32 => 0,
            Dtype::U8 => 1,
        }
    }

    /// The type with this code.
    pub fn from_code(c: u32) -> Option<Self> {
        match c {
            0 => Some(Dtype::F32),
            1 => Some(Dtype::U8),
            _ => None,
        }
    }

    /// Words (4 bytes) that `elements` elements occupy.
    pub fn words(self, elements: usize) -> usize {
        match self {
            Dtype::F32 => elements,
            Dtype::U8 => elements.div_ceil(4),
        }
    }

    /// Lower-case name (`f32`, `u8`).
    pub fn name(self) -> &'static str {
        match self {
            Dtype::F32 => "f32",
            Dtype::U8 => "u8",
        }
    }
}

impl std::fmt::Display for Dtype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Why a layout could not be built, or a payload does not match it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum LayoutError {
    /// More than [`MAX_TENSORS`] tensors.
    #[error("layout has {0} tensors, at most {MAX_TENSORS} fit in a header")]
    TooManyTensors(usize),
    /// A tensor has rank 0 or above 4, or a zero dimension.
    #[error("tensor `{name}` has an unsupported shape {shape:?} (rank 1..=4, no zero dimension)")]
    BadShape {
        /// The tensor.
        name: &'static str,
        /// Its shape.
        shape: Vec<usize>,
    },
    /// No tensor of that name.
    #[error("no tensor named `{0}` in the layout")]
    UnknownTensor(String),
    /// The tensor has another element type than the accessor reads.
    #[error("tensor `{name}` holds {got} elements, it was read as {want}")]
    WrongDtype {
        /// The tensor.
        name: String,
        /// Its element type.
        got: Dtype,
        /// The type the caller asked for.
        want: Dtype,
    },
    /// The header declares another element type for a tensor than the configuration gives.
    #[error(
        "declared tensor #{index} (`{name}`) has dtype code {got}, the configuration says {want}"
    )]
    DtypeMismatch {
        /// Position in the layout.
        index: usize,
        /// Its name.
        name: &'static str,
        /// Declared code.
        got: u32,
        /// Expected type.
        want: Dtype,
    },
    /// The header declares another layout than the configuration gives.
    #[error(
        "declared tensor #{index} (`{name}`) is offset {got_offset} shape {got_shape:?}, the configuration says offset {want_offset} shape {want_shape:?}"
    )]
    Mismatch {
        /// Position in the layout.
        index: usize,
        /// Its name.
        name: &'static str,
        /// Declared offset.
        got_offset: u64,
        /// Declared shape.
        got_shape: Vec<u32>,
        /// Expected offset.
        want_offset: usize,
        /// Expected shape.
        want_shape: Vec<usize>,
    },
    /// The header declares another number of tensors or another layout id.
    #[error(
        "declared layout has {got} tensors (id {got_id:#x}), the configuration gives {want} (id {want_id:#x})"
    )]
    WrongLayout {
        /// Declared count.
        got: u32,
        /// Declared id.
        got_id: u64,
        /// Expected count.
        want: usize,
        /// Expected id.
        want_id: u64,
    },
    /// The payload slice is shorter or longer than the layout.
    #[error("payload holds {got} words, the layout needs {want}")]
    WrongLength {
        /// Words in the payload.
        got: usize,
        /// Words the layout needs.
        want: usize,
    },
}

/// One named tensor: its place in the payload.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSpec {
    /// Name (stable; part of the layout id).
    pub name: &'static str,
    /// Dimensions; the first `rank` are used.
    pub shape: [usize; 4],
    /// Number of dimensions.
    pub rank: usize,
    /// Offset of the first element, in words.
    pub offset: usize,
    /// Number of words the tensor occupies (its element count for `f32`).
    pub len: usize,
    /// Element type.
    pub dtype: Dtype,
}

impl TensorSpec {
    /// The used dimensions.
    pub fn dims(&self) -> &[usize] {
        &self.shape[..self.rank]
    }

    /// Number of elements (the product of the dimensions).
    pub fn elements(&self) -> usize {
        self.dims().iter().product()
    }

    /// The bytes of this `u8` tensor inside `words`, its own span of the payload (as
    /// [`TensorLayout::split`] gives it); the padding of the last word is left out.
    pub fn bytes<'a>(&self, words: &'a [f32]) -> Result<&'a [u8], LayoutError> {
        self.expect(Dtype::U8)?;
        let b: &[u8] = bytemuck::cast_slice(words);
        b.get(..self.elements()).ok_or(LayoutError::WrongLength {
            got: words.len(),
            want: self.len,
        })
    }

    /// As [`Self::bytes`], mutable.
    pub fn bytes_mut<'a>(&self, words: &'a mut [f32]) -> Result<&'a mut [u8], LayoutError> {
        self.expect(Dtype::U8)?;
        let got = words.len();
        let b: &mut [u8] = bytemuck::cast_slice_mut(words);
        b.get_mut(..self.elements())
            .ok_or(LayoutError::WrongLength {
                got,
                want: self.len,
            })
    }

    fn expect(&self, want: Dtype) -> Result<(), LayoutError> {
        if self.dtype == want {
            Ok(())
        } else {
            Err(LayoutError::WrongDtype {
                name: self.name.to_string(),
                got: self.dtype,
                want,
            })
        }
    }
}

/// The tensors of one payload, contiguous and in order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorLayout {
    specs: Vec<TensorSpec>,
    total: usize,
    id: u64,
}

/// Tensor names of the sensor frame.
pub mod frame {
    /// The native camera frames, `u8` `[cameras, native_height, native_width, 3]`: BGR,
    /// row-major, as CARLA delivers them (official camera order FRONT, FRONT_RIGHT,
    /// FRONT_LEFT, BACK, BACK_LEFT, BACK_RIGHT). Perception preprocesses them itself.
    pub const IMAGES: &str = "images";
    /// Projection matrices, lidar to native image pixels (`viewpad(K) · lidar2cam`),
    /// row-major `[cameras, 4, 4]`.
    pub const PROJECTION: &str = "projection";
    /// Ego pose `lidar2global` `[4, 4]` (row-major; lidar x right, y forward, z up).
    pub const LIDAR2GLOBAL: &str = "lidar2global";
    /// Ego status `[x, y, yaw, speed, accel, steer, yaw_rate, 0]` (world frame).
    pub const EGO_STATUS: &str = "ego_status";
    /// The official agent's command after `extend_cmd`/`refine_cmd`, `[1]`: 0..=5, the row of
    /// the drive-path head's `cmd_codebook` (LEFT, RIGHT, STRAIGHT, LANEFOLLOW,
    /// CHANGELANELEFT, CHANGELANERIGHT).
    pub const NAV_COMMAND: &str = "nav.command";
    /// The near route target point in the ego (lidar) frame `[2]`, metres.
    pub const NAV_TP_NEAR: &str = "nav.tp_near";
    /// The far route target point in the ego (lidar) frame `[2]`, metres.
    pub const NAV_TP_FAR: &str = "nav.tp_far";
    /// The scene's ground truth of the nearest traffic light ahead on the route `[2]`:
    /// `[state, distance_m]`, state coded as the longitudinal head's `light_state` (0 none,
    /// 1 red, 2 yellow, 3 green), distance along the route from the ego (0 when none). Not a
    /// model input (the official model perceives lights): carried for the record and the run
    /// summary.
    pub const SCENE_LIGHT: &str = "scene.light";
}

/// Tensor names of the perception output: the model's outputs
/// (`aligndrive_model::perception::OUTPUT_NAMES`, in the model's order, so the graph writes
/// them straight into the loaned sample), then the frame tensors the planning stages need,
/// passed through (so planning never has to match frames to features).
pub mod features {
    /// FPN features of every camera and level, channels-last and level-major: per level, per
    /// camera `[h_l, w_l, C]`, flat (the deformable sampler's layout: planning samples the
    /// sample in place).
    pub const FPN: &str = "features";
    /// Final box states `[N_a, 11]`.
    pub const DET_ANCHOR: &str = "det.anchor";
    /// Class logits `[N_a, classes]`.
    pub const DET_CLS: &str = "det.cls";
    /// Per-step 2 Hz trajectory of every agent `[N_a, 6, 2]`.
    pub const DET_TRAJ: &str = "det.traj";
    /// Detection score `[N_a]`.
    pub const DET_SCORE: &str = "det.score";
    /// Decoded boxes `[N_a, 10]`.
    pub const DET_BOXES: &str = "det.boxes";
    /// Final map polylines `[N_m, 2P]`.
    pub const MAP_ANCHOR: &str = "map.anchor";
    /// Map class logits `[N_m, classes]`.
    pub const MAP_CLS: &str = "map.cls";
    /// Final map features `[N_m, C]`.
    pub const MAP_FINAL_FEAT: &str = "map.final_feat";
    /// Final map anchor embeddings `[N_m, C]`.
    pub const MAP_FINAL_EMBED: &str = "map.final_embed";
    /// Map score `[N_m]`.
    pub const MAP_SCORE: &str = "map.score";
    /// Fusion: top agents per layer `[L-1, Fa, C]` (and `_embed`, `_dist`).
    pub const FUSION_AGENT_FEAT: &str = "fusion.agent_feat";
    /// Fusion: agent anchor embeddings `[L-1, Fa, C]`.
    pub const FUSION_AGENT_EMBED: &str = "fusion.agent_embed";
    /// Fusion: agent distances `[L-1, Fa]`.
    pub const FUSION_AGENT_DIST: &str = "fusion.agent_dist";
    /// Fusion: top map instances per layer `[L-1, Fm, C]`.
    pub const FUSION_MAP_FEAT: &str = "fusion.map_feat";
    /// Fusion: map anchor embeddings `[L-1, Fm, C]`.
    pub const FUSION_MAP_EMBED: &str = "fusion.map_embed";
    /// Fusion: map distances `[L-1, Fm]`.
    pub const FUSION_MAP_DIST: &str = "fusion.map_dist";
    /// Fusion: the previous frame's top agents `[Fa, C]`.
    pub const FUSION_TEMP_FEAT: &str = "fusion.temp_feat";
    /// Fusion: their embeddings `[Fa, C]`.
    pub const FUSION_TEMP_EMBED: &str = "fusion.temp_embed";
    /// Fusion: their distances `[Fa]`.
    pub const FUSION_TEMP_DIST: &str = "fusion.temp_dist";
    /// Fusion: 1 when the det bank had memory this frame `[1]`.
    pub const FUSION_TEMP_VALID: &str = "fusion.temp_valid";
    /// Projection matrices of the NETWORK input (after perception's resize and crop)
    /// `[cameras, 4, 4]`: what every deformable aggregation downstream projects with.
    pub const PROJECTION: &str = "frame.projection";
    /// Passed-through ego pose `[4, 4]`.
    pub const LIDAR2GLOBAL: &str = "frame.lidar2global";
    /// Passed-through ego status `[8]`.
    pub const EGO_STATUS: &str = "frame.ego_status";
    /// Passed-through command `[1]`.
    pub const NAV_COMMAND: &str = "nav.command";
    /// Passed-through near target point `[2]`.
    pub const NAV_TP_NEAR: &str = "nav.tp_near";
    /// Passed-through far target point `[2]`.
    pub const NAV_TP_FAR: &str = "nav.tp_far";
    /// Passed-through ground-truth traffic light `[2]` (record only).
    pub const SCENE_LIGHT: &str = "scene.light";
    /// Frame tensors copied unchanged behind the model's outputs `(features name, frame name)`
    /// (the projection is written by perception's preprocessing, not copied).
    pub const PASS_THROUGH: [(&str, &str); 6] = [
        (LIDAR2GLOBAL, super::frame::LIDAR2GLOBAL),
        (EGO_STATUS, super::frame::EGO_STATUS),
        (NAV_COMMAND, super::frame::NAV_COMMAND),
        (NAV_TP_NEAR, super::frame::NAV_TP_NEAR),
        (NAV_TP_FAR, super::frame::NAV_TP_FAR),
        (SCENE_LIGHT, super::frame::SCENE_LIGHT),
    ];
}

/// Tensor names of the drive-path output: the head's outputs
/// (`aligndrive_model::drive_path::OUTPUT_NAMES`), then the pass-through for control.
pub mod paths {
    /// Per-step 2 m path of every mode `[M, 15, 2]`.
    pub const PATH_STEP: &str = "path.step";
    /// Absolute 2 m path of every mode `[M, 15, 2]`.
    pub const PATH_ABS: &str = "path.abs";
    /// Mode logits `[M]`.
    pub const PATH_LOGITS: &str = "path.logits";
    /// Mean final plan feature per mode `[M, C]`.
    pub const PATH_MODE_FEAT: &str = "path.mode_feat";
    /// Passed-through ego status `[8]`.
    pub const EGO_STATUS: &str = "frame.ego_status";
    /// Passed-through command `[1]`.
    pub const NAV_COMMAND: &str = "nav.command";
    /// Passed-through ground-truth traffic light `[2]` (record only).
    pub const SCENE_LIGHT: &str = "scene.light";
    /// Copied from the features payload `(paths name, features name)`.
    pub const PASS_THROUGH: [(&str, &str); 3] = [
        (EGO_STATUS, super::features::EGO_STATUS),
        (NAV_COMMAND, super::features::NAV_COMMAND),
        (SCENE_LIGHT, super::features::SCENE_LIGHT),
    ];
}

/// Tensor names of the plan: the longitudinal head's outputs
/// (`aligndrive_model::longitudinal::OUTPUT_NAMES`), the selection's
/// (`aligndrive_model::selection::SelectionLayout`), then the pass-through for control.
pub mod plan {
    /// Selected drive-path mode `[1]`.
    pub const MODE: &str = "mode";
    /// Selected speed candidate `[1]`.
    pub const CANDIDATE: &str = "candidate";
    /// Final 5 Hz waypoints `[15, 2]`, absolute, ego frame.
    pub const WAYPOINTS: &str = "waypoints";
    /// The fastest candidate above the rule threshold `[15, 2]` (the creep trajectory).
    pub const FASTEST_WAYPOINTS: &str = "fastest_waypoints";
    /// Traffic light state the head found `[1]` (0 none, 1..3).
    pub const LIGHT_STATE: &str = "long.light_state";
    /// Fallback the selection took `[1]` (0 none).
    pub const FALLBACK: &str = "fallback";
    /// Whether each candidate collides `[5]`.
    pub const COLLIDES: &str = "collides";
    /// Passed-through ego status `[8]`.
    pub const EGO_STATUS: &str = "frame.ego_status";
    /// Passed-through command `[1]`.
    pub const NAV_COMMAND: &str = "nav.command";
    /// Passed-through ground-truth traffic light `[2]`: for the launcher's progress line and
    /// run summary, beside the head's perceived [`LIGHT_STATE`]; control does not read it.
    pub const SCENE_LIGHT: &str = "scene.light";
    /// Copied from the paths payload `(plan name, paths name)`.
    pub const PASS_THROUGH: [(&str, &str); 3] = [
        (EGO_STATUS, super::paths::EGO_STATUS),
        (NAV_COMMAND, super::paths::NAV_COMMAND),
        (SCENE_LIGHT, super::paths::SCENE_LIGHT),
    ];
}

/// Box state width of `det.anchor` (the model's `BOX_DIM`).
pub const BOX_DIM: usize = aligndrive_model::perception::BOX_DIM;
/// Decoded box width of `det.boxes` (the model's `DECODED_BOX_DIM`).
pub const DECODED_BOX_DIM: usize = aligndrive_model::perception::DECODED_BOX_DIM;

/// The selection's sizes at `cfg` (the longitudinal head's modes, speeds, steps and agents).
pub fn selection_dims(cfg: &Config) -> aligndrive_model::selection::SelectionDims {
    let l = &cfg.longitudinal;
    aligndrive_model::selection::SelectionDims {
        modes: l.modes,
        candidates: l.speed_range.len(),
        steps: l.path_points,
        path_points: l.path_points,
        agents: l.agents_top_k,
    }
}

impl TensorLayout {
    /// Builds a contiguous layout of `f32` tensors from `(name, shape)` pairs.
    pub fn new(tensors: &[(&'static str, &[usize])]) -> Result<Self, LayoutError> {
        let typed: Vec<_> = tensors.iter().map(|(n, d)| (*n, Dtype::F32, *d)).collect();
        Self::typed(&typed)
    }

    /// Builds a contiguous layout from `(name, element type, shape)` triples.
    pub fn typed(tensors: &[(&'static str, Dtype, &[usize])]) -> Result<Self, LayoutError> {
        if tensors.len() > MAX_TENSORS {
            return Err(LayoutError::TooManyTensors(tensors.len()));
        }
        let mut specs = Vec::with_capacity(tensors.len());
        let mut offset = 0usize;
        // FNV-1a over names and shapes: cheap, stable across processes and builds.
        let mut id: u64 = 0xcbf2_9ce4_8422_2325;
        let mut mix = |bytes: &[u8]| {
            for b in bytes {
                id ^= u64::from(*b);
                id = id.wrapping_mul(0x0100_0000_01b3);
            }
        };
        for (name, dtype, dims) in tensors {
            if dims.is_empty() || dims.len() > 4 || dims.contains(&0) {
                return Err(LayoutError::BadShape {
                    name,
                    shape: dims.to_vec(),
                });
            }
            let mut shape = [1usize; 4];
            shape[..dims.len()].copy_from_slice(dims);
            let len = dtype.words(dims.iter().product());
            mix(name.as_bytes());
            mix(&dtype.code().to_le_bytes());
            for d in *dims {
                mix(&(*d as u64).to_le_bytes());
            }
            specs.push(TensorSpec {
                name,
                shape,
                rank: dims.len(),
                offset,
                len,
                dtype: *dtype,
            });
            offset += len;
        }
        Ok(Self {
            specs,
            total: offset,
            id,
        })
    }

    /// The sensor frame: the native `u8` BGR camera frames (`[input]` size), their native
    /// projections, the pose, the ego status, the navigation inputs and the scene's traffic
    /// light ground truth.
    pub fn frame(cfg: &Config) -> Result<Self, LayoutError> {
        let (m, i) = (&cfg.model, &cfg.input);
        Self::typed(&[
            (
                frame::IMAGES,
                Dtype::U8,
                &[m.cameras, i.native_height, i.native_width, 3],
            ),
            (frame::PROJECTION, Dtype::F32, &[m.cameras, 4, 4]),
            (frame::LIDAR2GLOBAL, Dtype::F32, &[4, 4]),
            (frame::EGO_STATUS, Dtype::F32, &[8]),
            (frame::NAV_COMMAND, Dtype::F32, &[1]),
            (frame::NAV_TP_NEAR, Dtype::F32, &[2]),
            (frame::NAV_TP_FAR, Dtype::F32, &[2]),
            (frame::SCENE_LIGHT, Dtype::F32, &[2]),
        ])
    }

    /// The perception output: the model's outputs in its order (its own
    /// `perception::OutputLayout`, so the two cannot disagree), then the network projection and
    /// the pass-through frame tensors.
    pub fn features(cfg: &Config) -> Result<Self, LayoutError> {
        use features as f;
        let model = aligndrive_model::perception::OutputLayout::new(&cfg.model);
        let mut t: Vec<(&'static str, &[usize])> = model
            .entries()
            .iter()
            .map(|e| (e.name, e.shape.as_slice()))
            .collect();
        let cams = [cfg.model.cameras, 4, 4];
        t.extend([
            (f::PROJECTION, &cams[..]),
            (f::LIDAR2GLOBAL, &[4, 4][..]),
            (f::EGO_STATUS, &[8][..]),
            (f::NAV_COMMAND, &[1][..]),
            (f::NAV_TP_NEAR, &[2][..]),
            (f::NAV_TP_FAR, &[2][..]),
            (f::SCENE_LIGHT, &[2][..]),
        ]);
        Self::new(&t)
    }

    /// Words of the model's outputs at the start of the features payload.
    pub fn model_outputs_len(&self) -> usize {
        self.specs
            .iter()
            .take_while(|s| aligndrive_model::perception::OUTPUT_NAMES.contains(&s.name))
            .map(|s| s.len)
            .sum()
    }

    /// The drive-path output: the head's `DrivePathLayout`, then the pass-through.
    pub fn paths(cfg: &Config) -> Result<Self, LayoutError> {
        use aligndrive_model::drive_path::{DrivePathLayout, DrivePathShape};
        let model = DrivePathLayout::new(&DrivePathShape::new(&cfg.model, &cfg.drive_path));
        let mut t: Vec<(&'static str, &[usize])> = model
            .entries()
            .iter()
            .map(|e| (e.name, e.shape.as_slice()))
            .collect();
        t.extend([
            (paths::EGO_STATUS, &[8][..]),
            (paths::NAV_COMMAND, &[1][..]),
            (paths::SCENE_LIGHT, &[2][..]),
        ]);
        Self::new(&t)
    }

    /// The plan: the longitudinal head's layout, the selection's, then the pass-through.
    pub fn plan(cfg: &Config) -> Result<Self, LayoutError> {
        use aligndrive_model::longitudinal::LongitudinalLayout;
        use aligndrive_model::selection::SelectionLayout;
        let long = LongitudinalLayout::from_config(&cfg.longitudinal);
        let sel = SelectionLayout::new(crate::layout::selection_dims(cfg));
        let mut t: Vec<(&'static str, &[usize])> = long
            .entries()
            .iter()
            .map(|e| (e.name, e.shape.as_slice()))
            .collect();
        t.extend(sel.entries().iter().map(|e| (e.name, e.shape.as_slice())));
        t.extend([
            (plan::EGO_STATUS, &[8][..]),
            (plan::NAV_COMMAND, &[1][..]),
            (plan::SCENE_LIGHT, &[2][..]),
        ]);
        Self::new(&t)
    }

    /// Total words (4 bytes each) of a payload.
    pub fn len(&self) -> usize {
        self.total
    }

    /// True when the layout has no tensor.
    pub fn is_empty(&self) -> bool {
        self.specs.is_empty()
    }

    /// Hash of names and shapes.
    pub fn id(&self) -> u64 {
        self.id
    }

    /// The tensors in order.
    pub fn specs(&self) -> &[TensorSpec] {
        &self.specs
    }

    /// The tensor called `name`.
    pub fn get(&self, name: &str) -> Result<&TensorSpec, LayoutError> {
        self.specs
            .iter()
            .find(|s| s.name == name)
            .ok_or_else(|| LayoutError::UnknownTensor(name.to_string()))
    }

    /// The floats of `f32` tensor `name` inside `data` (a payload of this layout).
    pub fn tensor<'a>(&self, data: &'a [f32], name: &str) -> Result<&'a [f32], LayoutError> {
        self.check_len(data.len())?;
        let s = self.get(name)?;
        s.expect(Dtype::F32)?;
        Ok(&data[s.offset..s.offset + s.len])
    }

    /// The floats of `f32` tensor `name` inside `data`, mutable.
    pub fn tensor_mut<'a>(
        &self,
        data: &'a mut [f32],
        name: &str,
    ) -> Result<&'a mut [f32], LayoutError> {
        self.check_len(data.len())?;
        let s = self.get(name)?;
        s.expect(Dtype::F32)?;
        Ok(&mut data[s.offset..s.offset + s.len])
    }

    /// The bytes of `u8` tensor `name` inside `data` (read in place, no copy).
    pub fn tensor_u8<'a>(&self, data: &'a [f32], name: &str) -> Result<&'a [u8], LayoutError> {
        self.check_len(data.len())?;
        let s = self.get(name)?;
        s.bytes(&data[s.offset..s.offset + s.len])
    }

    /// The bytes of `u8` tensor `name` inside `data`, mutable.
    pub fn tensor_u8_mut<'a>(
        &self,
        data: &'a mut [f32],
        name: &str,
    ) -> Result<&'a mut [u8], LayoutError> {
        self.check_len(data.len())?;
        let s = self.get(name)?;
        s.bytes_mut(&mut data[s.offset..s.offset + s.len])
    }

    /// Splits a payload into one disjoint mutable slice per tensor, in layout order, without
    /// allocating (`N` must equal the number of tensors).
    pub fn split_mut<'a, const N: usize>(
        &self,
        data: &'a mut [f32],
    ) -> Result<[&'a mut [f32]; N], LayoutError> {
        self.check_len(data.len())?;
        if N != self.specs.len() {
            return Err(LayoutError::WrongLayout {
                got: N as u32,
                got_id: 0,
                want: self.specs.len(),
                want_id: self.id,
            });
        }
        let mut rest = data;
        Ok(std::array::from_fn(|i| {
            let (head, tail) = std::mem::take(&mut rest).split_at_mut(self.specs[i].len);
            rest = tail;
            head
        }))
    }

    /// Splits a payload into one slice per tensor, in layout order, without allocating.
    pub fn split<'a, const N: usize>(
        &self,
        data: &'a [f32],
    ) -> Result<[&'a [f32]; N], LayoutError> {
        self.check_len(data.len())?;
        if N != self.specs.len() {
            return Err(LayoutError::WrongLayout {
                got: N as u32,
                got_id: 0,
                want: self.specs.len(),
                want_id: self.id,
            });
        }
        Ok(std::array::from_fn(|i| {
            let s = &self.specs[i];
            &data[s.offset..s.offset + s.len]
        }))
    }

    /// Writes the layout into a header.
    pub fn declare(&self, header: &mut FrameHeader) {
        header.n_tensors = self.specs.len() as u32;
        header.layout_id = self.id;
        for (i, (d, s)) in header.tensors.iter_mut().zip(&self.specs).enumerate() {
            let mut shape = [1u32; 4];
            for (o, v) in shape.iter_mut().zip(s.dims()) {
                *o = *v as u32;
            }
            *d = TensorDesc {
                offset: s.offset as u64,
                len: s.len as u64,
                shape,
                rank: s.rank as u32,
                index: i as u32,
                dtype: s.dtype.code(),
                reserved: 0,
            };
        }
    }

    /// Checks a received header's declaration and the payload length against this layout.
    pub fn check(&self, header: &FrameHeader, payload_len: usize) -> Result<(), LayoutError> {
        if header.n_tensors as usize != self.specs.len() || header.layout_id != self.id {
            return Err(LayoutError::WrongLayout {
                got: header.n_tensors,
                got_id: header.layout_id,
                want: self.specs.len(),
                want_id: self.id,
            });
        }
        for (i, (d, s)) in header.tensors.iter().zip(&self.specs).enumerate() {
            let shape_ok = d.rank as usize == s.rank
                && d.shape[..s.rank]
                    .iter()
                    .zip(s.dims())
                    .all(|(a, b)| *a as usize == *b);
            if d.offset as usize != s.offset || d.len as usize != s.len || !shape_ok {
                return Err(LayoutError::Mismatch {
                    index: i,
                    name: s.name,
                    got_offset: d.offset,
                    got_shape: d.shape[..(d.rank as usize).min(4)].to_vec(),
                    want_offset: s.offset,
                    want_shape: s.dims().to_vec(),
                });
            }
            if d.dtype != s.dtype.code() {
                return Err(LayoutError::DtypeMismatch {
                    index: i,
                    name: s.name,
                    got: d.dtype,
                    want: s.dtype,
                });
            }
        }
        self.check_len(payload_len)
    }

    fn check_len(&self, got: usize) -> Result<(), LayoutError> {
        if got != self.total {
            return Err(LayoutError::WrongLength {
                got,
                want: self.total,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Stage;

    fn tiny() -> Config {
        Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap()
    }

    #[test]
    fn paper_feature_size_matches_the_issue() {
        let cfg = Config::embedded_default();
        let l = TensorLayout::features(&cfg).unwrap();
        let fpn = l.get(features::FPN).unwrap().len;
        assert_eq!(fpn, 6 * 256 * (88 * 160 + 44 * 80 + 22 * 40 + 11 * 20));
        assert_eq!(fpn, cfg.model.feature_len());
        // The official perception's 24 outputs, the network projection and 6 passed through.
        assert_eq!(l.specs().len(), 31);
        assert_eq!(
            l.model_outputs_len(),
            aligndrive_model::perception::OutputLayout::new(&cfg.model).total_len()
        );
        assert!(l.model_outputs_len() < l.len());
        assert!(l.len() * 4 > 115_000_000);
    }

    #[test]
    fn declare_then_check_round_trips_and_detects_mismatch() {
        let cfg = tiny();
        let l = TensorLayout::plan(&cfg).unwrap();
        let mut h = FrameHeader::new(Stage::Longitudinal, 1, 1);
        l.declare(&mut h);
        l.check(&h, l.len()).unwrap();
        assert!(matches!(
            l.check(&h, l.len() - 1),
            Err(LayoutError::WrongLength { .. })
        ));
        let mut bad = h;
        bad.tensors[2].shape[0] += 1;
        assert!(matches!(
            l.check(&bad, l.len()),
            Err(LayoutError::Mismatch { index: 2, .. })
        ));
        let other = TensorLayout::paths(&cfg).unwrap();
        assert!(matches!(
            other.check(&h, other.len()),
            Err(LayoutError::WrongLayout { .. })
        ));
    }

    #[test]
    fn split_mut_gives_disjoint_slices_at_offsets() {
        let cfg = tiny();
        let l = TensorLayout::paths(&cfg).unwrap();
        let mut data = vec![0.0f32; l.len()];
        let base = data.as_ptr() as usize;
        let [step, abs, logits, ..] = l.split_mut::<9>(&mut data).unwrap();
        step.fill(2.0);
        abs.fill(1.0);
        logits.fill(3.0);
        assert_eq!(
            abs.as_ptr() as usize - base,
            l.get(paths::PATH_ABS).unwrap().offset * 4
        );
        assert_eq!(l.tensor(&data, paths::PATH_LOGITS).unwrap(), &[3.0; 6]);
        assert!(l.split_mut::<8>(&mut data).is_err());
    }

    #[test]
    fn frame_images_are_native_u8_packed_four_per_word() {
        let cfg = Config::embedded_default();
        let l = TensorLayout::frame(&cfg).unwrap();
        let img = l.get(frame::IMAGES).unwrap();
        assert_eq!(img.dims(), &[6, 900, 1600, 3]);
        assert_eq!((img.dtype, img.elements()), (Dtype::U8, 25_920_000));
        assert_eq!(img.len, 6_480_000);
        let proj = l.get(frame::PROJECTION).unwrap();
        assert_eq!((proj.offset, proj.dtype), (img.len, Dtype::F32));
        // A byte count that is not a multiple of 4 is padded to a whole word.
        let odd = TensorLayout::typed(&[("b", Dtype::U8, &[5]), ("f", Dtype::F32, &[2])]).unwrap();
        assert_eq!((odd.get("f").unwrap().offset, odd.len()), (2, 4));
    }

    #[test]
    fn u8_tensors_are_read_as_bytes_and_refuse_float_access() {
        let l =
            TensorLayout::typed(&[("px", Dtype::U8, &[2, 3]), ("x", Dtype::F32, &[2])]).unwrap();
        let mut data = vec![0.0f32; l.len()];
        l.tensor_u8_mut(&mut data, "px")
            .unwrap()
            .copy_from_slice(&[1, 2, 3, 4, 5, 255]);
        l.tensor_mut(&mut data, "x").unwrap().fill(7.0);
        assert_eq!(l.tensor_u8(&data, "px").unwrap(), &[1, 2, 3, 4, 5, 255]);
        assert_eq!(l.tensor(&data, "x").unwrap(), &[7.0, 7.0]);
        assert!(matches!(
            l.tensor(&data, "px"),
            Err(LayoutError::WrongDtype {
                got: Dtype::U8,
                want: Dtype::F32,
                ..
            })
        ));
        assert!(l.tensor_u8(&data, "x").is_err());
        let [px, _] = l.split::<2>(&data).unwrap();
        assert_eq!(l.specs()[0].bytes(px).unwrap()[5], 255);
    }

    #[test]
    fn a_declared_dtype_change_is_refused() {
        let cfg = tiny();
        let l = TensorLayout::frame(&cfg).unwrap();
        let mut h = FrameHeader::new(Stage::Sensor, 1, 1);
        l.declare(&mut h);
        l.check(&h, l.len()).unwrap();
        h.tensors[0].dtype = Dtype::F32.code();
        assert!(matches!(
            l.check(&h, l.len()),
            Err(LayoutError::DtypeMismatch { index: 0, .. })
        ));
        // The element type is part of the layout id.
        let a = TensorLayout::typed(&[("t", Dtype::U8, &[8])]).unwrap();
        let b = TensorLayout::typed(&[("t", Dtype::F32, &[8])]).unwrap();
        assert_ne!(a.id(), b.id());
    }

    #[test]
    fn bad_shapes_are_refused() {
        assert!(matches!(
            TensorLayout::new(&[("x", &[2, 0])]),
            Err(LayoutError::BadShape { .. })
        ));
        let n = crate::MAX_TENSORS + 1;
        let many: Vec<(&'static str, &[usize])> = (0..n).map(|_| ("x", &[1usize][..])).collect();
        assert!(matches!(
            TensorLayout::new(&many),
            Err(LayoutError::TooManyTensors(k)) if k == n
        ));
    }
}
