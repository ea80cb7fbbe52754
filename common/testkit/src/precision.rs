//! The accuracy of `model.precision = "bf16"` against fp32: the whole graph (perception →
//! drive path → longitudinal) built twice from one weight source, run on the same frames, every
//! output compared. Also the seeded synthetic perception frames the benchmarks and this
//! comparison use where no fixture exists.

use std::collections::HashMap;
use std::path::Path;

use aligndrive_config::{Config, Precision};
use aligndrive_model::drive_path::{DrivePathInputs, DrivePathLayout, FusionInputs};
use aligndrive_model::layout::TensorEntry;
use aligndrive_model::longitudinal::{LongitudinalInputs, LongitudinalLayout};
use aligndrive_model::perception::PerceptionInput;
use aligndrive_nn::FeatureGeometry;

use crate::fixtures::read_safetensors;
use crate::graph::{Graph, load_graph};

/// One frame's perception inputs, owned.
#[derive(Clone, Debug)]
pub struct Frame {
    /// Images `[Ncam, 3, H, W]` (normalised, network size).
    pub images: Vec<f32>,
    /// Projections `[Ncam, 4, 4]` (lidar → network-size image).
    pub projection: Vec<f32>,
    /// Ego pose `[4, 4]`.
    pub lidar2global: Vec<f32>,
    /// Camera time (s).
    pub timestamp: f64,
}

impl Frame {
    /// The frame as the perception graph's input.
    pub fn input(&self) -> PerceptionInput<'_> {
        PerceptionInput {
            images: &self.images,
            projection: &self.projection,
            lidar2global: &self.lidar2global,
            timestamp: self.timestamp,
        }
    }
}

/// `n` frames of seeded noise images in `[-2, 2)` seen by the official rig (projected to the
/// network input), the ego moving 2 m forward and 0.5 s per frame.
pub fn synthetic_frames(cfg: &Config, n: usize) -> Result<Vec<Frame>, String> {
    let m = &cfg.model;
    let mut s = 0x5eed_u64;
    let mut next = move || {
        s = s.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = s;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32 * 4.0 - 2.0
    };
    let native = aligndrive_camera::CameraRig::from_config(cfg)
        .map_err(|e| e.to_string())?
        .projections();
    let mut projection = vec![0.0f32; native.len()];
    aligndrive_camera::ImageTransform::from_config(&cfg.input)
        .apply(&native, &mut projection)
        .map_err(|e| e.to_string())?;
    Ok((0..n)
        .map(|k| {
            let images = (0..m.cameras * 3 * m.image_height * m.image_width)
                .map(|_| next())
                .collect();
            let mut l2g = vec![0.0f32; 16];
            for i in 0..4 {
                l2g[i * 5] = 1.0;
            }
            l2g[7] = 2.0 * k as f32;
            Frame {
                images,
                projection: projection.clone(),
                lidar2global: l2g,
                timestamp: 0.5 * k as f64,
            }
        })
        .collect())
}

/// The frames `f0, f1, ..` of a reference export's `inputs.safetensors`.
pub fn fixture_frames(path: &Path) -> Result<Vec<Frame>, String> {
    let t = read_safetensors(path)?;
    let get = |k: String| {
        t.get(&k)
            .ok_or_else(|| format!("{}: no `{k}`", path.display()))
    };
    let mut frames = Vec::new();
    while t.contains_key(&format!("f{}.images", frames.len())) {
        let k = frames.len();
        frames.push(Frame {
            images: get(format!("f{k}.images"))?.f32.clone(),
            projection: get(format!("f{k}.projection"))?.f32.clone(),
            lidar2global: get(format!("f{k}.lidar2global"))?.f32.clone(),
            timestamp: get(format!("f{k}.timestamp"))?.f64[0],
        });
    }
    Ok(frames)
}

/// One output's largest bf16 error over the frames.
#[derive(Clone, Debug)]
pub struct ErrorRow {
    /// Output name (`features`, `det.anchor`, `path.step`, `long.scores`, ...).
    pub name: String,
    /// Largest `|bf16 − fp32|` of any value in any frame.
    pub max_abs: f32,
    /// Largest `|fp32|` in that output over the frames.
    pub max_ref: f32,
    /// Whether the output holds integers (indices, classes, a state): any difference there is a
    /// different selection rather than a rounding.
    pub discrete: bool,
}

impl ErrorRow {
    /// `max_abs / max_ref` (`max_abs` for an all-zero reference; NaN → ∞).
    pub fn rel(&self) -> f32 {
        if self.max_abs.is_nan() {
            f32::INFINITY
        } else if self.max_ref > 0.0 {
            self.max_abs / self.max_ref
        } else {
            self.max_abs
        }
    }
}

/// The outputs that hold integers stored as f32.
const DISCRETE: [&str; 3] = ["long.agent_index", "long.agent_class", "long.light_state"];

/// One graph and its output buffers, run frame by frame.
struct Run {
    g: Graph,
    geometry: FeatureGeometry,
    perception: Vec<f32>,
    path: Vec<f32>,
    long: Vec<f32>,
    path_layout: DrivePathLayout,
    long_layout: LongitudinalLayout,
}

impl Run {
    fn new(cfg: &Config) -> Result<Self, String> {
        let g = load_graph(cfg, None)?;
        let geometry = g.perception.feature_geometry().clone();
        let path_layout = DrivePathLayout::new(g.drive_path.shape());
        let long_layout = LongitudinalLayout::new(&g.longitudinal);
        Ok(Self {
            perception: vec![0.0; g.perception.layout().total_len()],
            path: vec![0.0; path_layout.len()],
            long: vec![0.0; long_layout.len()],
            g,
            geometry,
            path_layout,
            long_layout,
        })
    }

    /// One frame through the three parts (the drive path told to go straight on to fixed
    /// targets, as the tests of that head do).
    fn frame(&mut self, f: &Frame, image_wh: (f32, f32)) -> Result<(), String> {
        let layout = self.g.perception.layout().clone();
        let mut out = layout
            .split(&mut self.perception)
            .map_err(|e| e.to_string())?;
        self.g
            .perception
            .forward(&f.input(), &mut out)
            .map_err(|e| e.to_string())?;
        let get = |name: &str| out.get(name).ok_or_else(|| format!("no output `{name}`"));
        let maps = self
            .geometry
            .view(get("features")?)
            .ok_or("features do not match the FPN geometry")?;
        let inp = DrivePathInputs {
            features: maps,
            projection: &f.projection,
            image_wh,
            fusion: FusionInputs {
                agent_feat: get("fusion.agent_feat")?,
                agent_embed: get("fusion.agent_embed")?,
                agent_dist: get("fusion.agent_dist")?,
                map_feat: get("fusion.map_feat")?,
                map_embed: get("fusion.map_embed")?,
                map_dist: get("fusion.map_dist")?,
                temp_feat: get("fusion.temp_feat")?,
                temp_embed: get("fusion.temp_embed")?,
                temp_dist: get("fusion.temp_dist")?,
                temp_valid: get("fusion.temp_valid")?[0] > 0.5,
            },
            command: 3,
            tp_near: [0.5, 10.0],
            tp_far: [-2.0, 40.0],
            timestamp: f.timestamp,
        };
        let mut paths = self
            .path_layout
            .split(&mut self.path)
            .map_err(|e| e.to_string())?;
        self.g
            .drive_path
            .forward(&inp, &mut paths)
            .map_err(|e| e.to_string())?;
        let x = LongitudinalInputs {
            det_anchor: get("det.anchor")?,
            det_cls: get("det.cls")?,
            det_traj: get("det.traj")?,
            map_anchor: get("map.anchor")?,
            map_cls: get("map.cls")?,
            map_feat: get("map.final_feat")?,
            map_embed: get("map.final_embed")?,
            drive_paths: paths.path_step,
            mode_feature: paths.mode_feat,
        };
        let mut lo = self
            .long_layout
            .split(&mut self.long)
            .map_err(|e| e.to_string())?;
        self.g
            .longitudinal
            .forward(&x, &mut lo)
            .map_err(|e| e.to_string())?;
        Ok(())
    }

    /// Every output of the last frame by name, with its values.
    fn outputs(&self) -> Vec<(&'static str, &[f32])> {
        fn view<'b>(e: &TensorEntry, buf: &'b [f32]) -> (&'static str, &'b [f32]) {
            (e.name, &buf[e.offset..e.offset + e.len])
        }
        let p = self.g.perception.layout().entries().iter();
        let p = p.map(|e| view(e, &self.perception));
        let d = self
            .path_layout
            .entries()
            .iter()
            .map(|e| view(e, &self.path));
        let l = self
            .long_layout
            .entries()
            .iter()
            .map(|e| view(e, &self.long));
        p.chain(d).chain(l).collect()
    }
}

/// Builds the graph of `cfg` twice (fp32 and bf16, one generated weight source from the
/// config's seed), runs `frames` through both (perception → drive path → longitudinal, the
/// temporal memories carried over frames) and returns every output's largest error, in output
/// order. The bf16 graph's precision goes through `aligndrive_nn::precision::resolve`: on a CPU
/// without a bf16 kernel both runs are fp32 and every error is 0.
pub fn compare_precisions(cfg: &Config, frames: &[Frame]) -> Result<Vec<ErrorRow>, String> {
    let mut fp32_cfg = cfg.clone();
    fp32_cfg.model.precision = Precision::Fp32;
    let mut bf16_cfg = cfg.clone();
    bf16_cfg.model.precision = Precision::Bf16;
    let (mut a, mut b) = (Run::new(&fp32_cfg)?, Run::new(&bf16_cfg)?);
    let image_wh = (cfg.model.image_width as f32, cfg.model.image_height as f32);
    let mut rows: Vec<ErrorRow> = Vec::new();
    let mut index: HashMap<&'static str, usize> = HashMap::new();
    for f in frames {
        a.frame(f, image_wh)?;
        b.frame(f, image_wh)?;
        for ((name, want), (_, got)) in a.outputs().into_iter().zip(b.outputs()) {
            let i = *index.entry(name).or_insert_with(|| {
                rows.push(ErrorRow {
                    name: name.to_string(),
                    max_abs: 0.0,
                    max_ref: 0.0,
                    discrete: DISCRETE.contains(&name),
                });
                rows.len() - 1
            });
            let r = &mut rows[i];
            for (w, g) in want.iter().zip(got) {
                let e = (w - g).abs();
                r.max_abs = if e.is_nan() || r.max_abs.is_nan() {
                    f32::NAN
                } else {
                    r.max_abs.max(e)
                };
                r.max_ref = r.max_ref.max(w.abs());
            }
        }
    }
    Ok(rows)
}

/// A markdown table of `rows` (output, max |fp32|, max |bf16 − fp32|, relative).
pub fn format_error_rows(rows: &[ErrorRow]) -> String {
    let mut s = String::from(
        "| output | max abs fp32 | max abs error | relative |\n|---|---:|---:|---:|\n",
    );
    for r in rows {
        let kind = if r.discrete { " (integer)" } else { "" };
        s.push_str(&format!(
            "| {}{kind} | {:.3e} | {:.3e} | {:.2e} |\n",
            r.name,
            r.max_ref,
            r.max_abs,
            r.rel()
        ));
    }
    s
}
