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
use crate::perception::{row_group, row_perm};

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
    let mut noise = SplitMix(0x5eed);
    let mut next = move || noise.uniform(-2.0, 2.0);
    let projection = network_projection(cfg)?;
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

/// A seeded splitmix64 stream of uniform f32 values (the synthetic inputs' noise).
pub(crate) struct SplitMix(pub(crate) u64);

impl SplitMix {
    /// The next value in `[0, 1)` (24 random bits).
    pub(crate) fn unit(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
    }

    /// The next value in `[lo, hi)`.
    pub(crate) fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        self.unit() * (hi - lo) + lo
    }
}

/// The official rig's projections `[Ncam, 4, 4]` (lidar → network-size image) at `cfg`.
pub(crate) fn network_projection(cfg: &Config) -> Result<Vec<f32>, String> {
    let native = aligndrive_camera::CameraRig::from_config(cfg)
        .map_err(|e| e.to_string())?
        .projections();
    let mut projection = vec![0.0f32; native.len()];
    aligndrive_camera::ImageTransform::from_config(&cfg.input)
        .apply(&native, &mut projection)
        .map_err(|e| e.to_string())?;
    Ok(projection)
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
    /// For instance outputs (det, map and fusion rows): the largest error after matching each
    /// bf16 row to its nearest fp32 row of the group's defining tensor (`det.anchor`, ...; as
    /// the parity comparison does), where that reorders rows in some frame: a near-tie of
    /// the instance bank's or the fusion's top-k broken the other way moves whole rows.
    pub aligned_abs: Option<f32>,
    /// For the longitudinal head's selected agents (`long.agent_*`): rows, over the frames,
    /// whose agent the fp32 run did not select (a near-tie of the top-k broken the other way).
    /// `aligned_abs` then holds the error over the agents both runs selected, matched by index.
    pub unmatched: usize,
}

impl ErrorRow {
    /// `max_abs / max_ref` (`max_abs` for an all-zero reference; NaN → ∞).
    pub fn rel(&self) -> f32 {
        self.relative(self.max_abs)
    }

    /// The row-aligned error relative to `max_ref` where rows were reordered, else [`Self::rel`].
    pub fn rel_aligned(&self) -> f32 {
        self.aligned_abs.map_or(self.rel(), |a| self.relative(a))
    }

    fn relative(&self, abs: f32) -> f32 {
        if abs.is_nan() {
            f32::INFINITY
        } else if self.max_ref > 0.0 {
            abs / self.max_ref
        } else {
            abs
        }
    }
}

/// The outputs that hold integers stored as f32.
const DISCRETE: [&str; 3] = ["long.agent_index", "long.agent_class", "long.light_state"];

/// The longitudinal head's selection (indices of the agents it attends to) and the prefix of
/// the outputs that follow it row by row.
const AGENT_INDEX: &str = "long.agent_index";
const AGENT_ROWS: &str = "long.agent_";

/// For each bf16-selected agent row `i`, the fp32 row `j` that selected the same agent (None:
/// the fp32 run did not select it); None where every row matches its own.
fn agent_match(want: &[f32], got: &[f32]) -> Option<Vec<Option<usize>>> {
    let m: Vec<Option<usize>> = got
        .iter()
        .map(|g| want.iter().position(|w| w == g))
        .collect();
    m.iter()
        .enumerate()
        .any(|(i, j)| *j != Some(i))
        .then_some(m)
}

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

    /// Every output of the last frame with its entry (name, shape) and values.
    fn outputs(&self) -> Vec<(&TensorEntry, &[f32])> {
        fn view<'b>(e: &'b TensorEntry, buf: &'b [f32]) -> (&'b TensorEntry, &'b [f32]) {
            (e, &buf[e.offset..e.offset + e.len])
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
        let (want_all, got_all) = (a.outputs(), b.outputs());
        // Per row group and layer: the nearest-row matching of the group's defining tensor.
        let mut perms: HashMap<&str, Vec<Option<Vec<usize>>>> = HashMap::new();
        for ((e, want), (_, got)) in want_all.iter().zip(&got_all) {
            let Some((group, layered)) = row_group(e.name).filter(|(g, _)| *g == e.name) else {
                continue;
            };
            let (layers, n) = if layered {
                (e.shape[0], e.shape[1])
            } else {
                (1, e.shape[0])
            };
            let per = e.len / layers.max(1);
            let p = (0..layers)
                .map(|l| {
                    row_perm(
                        &want[l * per..(l + 1) * per],
                        &got[l * per..(l + 1) * per],
                        n,
                    )
                })
                .collect();
            perms.insert(group, p);
        }
        let agents = want_all
            .iter()
            .zip(&got_all)
            .find(|((e, _), _)| e.name == AGENT_INDEX)
            .and_then(|((_, want), (_, got))| agent_match(want, got));
        for ((e, want), (_, got)) in want_all.iter().zip(&got_all) {
            let name = e.name;
            let i = *index.entry(name).or_insert_with(|| {
                rows.push(ErrorRow {
                    name: name.to_string(),
                    max_abs: 0.0,
                    max_ref: 0.0,
                    discrete: DISCRETE.contains(&name),
                    aligned_abs: None,
                    unmatched: 0,
                });
                rows.len() - 1
            });
            let r = &mut rows[i];
            let plain = max_err(want, got);
            let before = r.max_abs;
            r.max_abs = nan_max(r.max_abs, plain);
            r.max_ref = want.iter().fold(r.max_ref, |m, w| m.max(w.abs()));
            let layer_perms = row_group(name).and_then(|(g, _)| perms.get(g));
            let selected = agents.as_ref().filter(|_| name.starts_with(AGENT_ROWS));
            let aligned = match (layer_perms, selected) {
                (_, Some(m)) => {
                    let w = e.len / m.len().max(1);
                    r.unmatched += m.iter().filter(|j| j.is_none()).count();
                    let err = m.iter().enumerate().filter_map(|(i, j)| {
                        let j = (*j)?;
                        Some(max_err(&want[j * w..(j + 1) * w], &got[i * w..(i + 1) * w]))
                    });
                    Some(err.fold(0.0, nan_max))
                }
                (layer_perms, None) => match layer_perms {
                    Some(lp) if lp.iter().any(Option::is_some) => {
                        let per = e.len / lp.len().max(1);
                        let mut aligned = want.to_vec();
                        for (l, p) in lp.iter().enumerate() {
                            let Some(p) = p else { continue };
                            let w = per / p.len().max(1);
                            for (i, &j) in p.iter().enumerate() {
                                let (dst, src) = (l * per + i * w, l * per + j * w);
                                aligned[dst..dst + w].copy_from_slice(&want[src..src + w]);
                            }
                        }
                        Some(max_err(&aligned, got))
                    }
                    _ => None,
                },
            };
            // The aligned error over frames: a frame without reordering counts as it is.
            r.aligned_abs = match (r.aligned_abs, aligned) {
                (None, None) => None,
                (None, Some(al)) => Some(nan_max(before, al)),
                (Some(prev), al) => Some(nan_max(prev, al.unwrap_or(plain))),
            };
        }
    }
    Ok(rows)
}

/// Largest `|w − g|` (NaN if any difference is NaN).
fn max_err(want: &[f32], got: &[f32]) -> f32 {
    want.iter()
        .zip(got)
        .fold(0.0f32, |m, (w, g)| nan_max(m, (w - g).abs()))
}

/// `max(a, b)` that keeps a NaN.
fn nan_max(a: f32, b: f32) -> f32 {
    if a.is_nan() || b.is_nan() {
        f32::NAN
    } else {
        a.max(b)
    }
}

/// A markdown table of `rows` (output, max |fp32|, max |bf16 − fp32|, relative, relative
/// after row alignment where rows moved).
pub fn format_error_rows(rows: &[ErrorRow]) -> String {
    let mut s = String::from(
        "| output | max abs fp32 | max abs error | relative | relative, rows aligned | rows not selected by fp32 |\n\
         |---|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let kind = if r.discrete { " (integer)" } else { "" };
        let aligned = r
            .aligned_abs
            .map_or("—".into(), |_| format!("{:.2e}", r.rel_aligned()));
        s.push_str(&format!(
            "| {}{kind} | {:.3e} | {:.3e} | {:.2e} | {aligned} | {} |\n",
            r.name,
            r.max_ref,
            r.max_abs,
            r.rel(),
            r.unmatched
        ));
    }
    s
}
