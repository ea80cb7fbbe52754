//! Shared by the examples (`parity`, `gen_weights`, `bench_perception`) and the parity tests:
//! build the whole graph from one weight source, read the fixtures written by
//! `tests/reference/export.py` / `export_planning.py`, run the Rust graph frame by frame,
//! compare.

#![allow(dead_code)]

pub mod alloc_count;
pub mod planning;

use std::collections::HashMap;
use std::path::Path;

use aligndrive_config::Config;
use aligndrive_model::perception::{OUTPUT_NAMES, Perception, PerceptionInput, PerceptionOptions};
use aligndrive_model::planning::{HEAD_PREFIX, Planner};
use aligndrive_nn::{LoadReport, WeightSource};
use safetensors::SafeTensors;
use safetensors::tensor::Dtype;

/// A tensor read from a fixture: shape and values (f64 kept for timestamps).
pub struct FixtureTensor {
    pub shape: Vec<usize>,
    pub f32: Vec<f32>,
    pub f64: Vec<f64>,
}

/// Reads every F32/F64 tensor of a safetensors file.
pub fn read_safetensors(path: &Path) -> Result<HashMap<String, FixtureTensor>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut out = HashMap::new();
    for (name, view) in st.iter() {
        let data = view.data();
        let (f32v, f64v): (Vec<f32>, Vec<f64>) = match view.dtype() {
            Dtype::F32 => {
                let v: Vec<f32> = data
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                (v.clone(), v.iter().map(|&x| f64::from(x)).collect())
            }
            Dtype::F64 => {
                let v: Vec<f64> = data
                    .chunks_exact(8)
                    .map(|b| f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
                    .collect();
                (v.iter().map(|&x| x as f32).collect(), v)
            }
            Dtype::I64 => {
                let v: Vec<i64> = data
                    .chunks_exact(8)
                    .map(|b| i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
                    .collect();
                (
                    v.iter().map(|&x| x as f32).collect(),
                    v.iter().map(|&x| x as f64).collect(),
                )
            }
            other => return Err(format!("{name}: unsupported dtype {other:?}")),
        };
        out.insert(
            name.to_string(),
            FixtureTensor {
                shape: view.shape().to_vec(),
                f32: f32v,
                f64: f64v,
            },
        );
    }
    Ok(out)
}

/// The whole graph (perception and planning) built against one weight source.
pub struct Graph {
    pub perception: Perception,
    pub planner: Planner,
    /// The source both stages were built from (for `gen_weights`: the generated checkpoint).
    pub source: WeightSource,
    pub report: LoadReport,
}

/// Builds Perception and the Planner from `weights` (one checkpoint holding both stages) or,
/// when `None`, from `WeightSource::generator([weights].seed)`; validated strictly (every
/// tensor of the file must be used by one of the two stages, unless `allow_unexpected`).
pub fn load_graph(cfg: &Config, weights: Option<&Path>) -> Result<Graph, String> {
    let source = match weights {
        Some(p) => WeightSource::from_file(p).map_err(|e| e.to_string())?,
        None => WeightSource::generator(cfg.weights.seed),
    };
    let opts = PerceptionOptions::from_planning(&cfg.planning);
    let perception = Perception::load_with(&cfg.model, &opts, &source.root());
    let planner =
        Planner::from_config(cfg, &source.root().pp(HEAD_PREFIX)).map_err(|e| e.to_string())?;
    let report = source
        .finish(cfg.weights.allow_unexpected)
        .map_err(|e| e.to_string())?;
    Ok(Graph {
        perception,
        planner,
        source,
        report,
    })
}

/// One compared tensor.
pub struct Row {
    pub name: String,
    pub max_abs: f32,
    pub max_ref: f32,
    /// Queries (rows) the instance bank ordered differently (a top-k near-tie), compared after
    /// aligning the rows; empty when compared as is.
    pub permuted: Vec<usize>,
    /// Indices / flags: must match exactly (`max_abs` is the largest difference).
    pub exact: bool,
}

/// The query group of a tensor and whether it is a per-layer snapshot `[L, N, ..]` (whose
/// block-0 slice precedes the bank update and keeps the learned order).
fn query_axis(name: &str) -> Option<(&'static str, bool)> {
    match name {
        "det.layer_feat" | "det.layer_embed" => Some(("det", true)),
        "map.layer_feat" | "map.layer_embed" => Some(("map", true)),
        n if n.starts_with("det.") || n.starts_with("motion.") => Some(("det", false)),
        n if n.starts_with("map.") => Some(("map", false)),
        _ => None,
    }
}

/// `p` with `got[i] ≈ want[p[i]]` (nearest row), if it is a bijection.
fn row_perm(want: &[f32], got: &[f32], rows: usize) -> Option<Vec<usize>> {
    let w = want.len() / rows.max(1);
    let mut p = Vec::with_capacity(rows);
    let mut used = vec![false; rows];
    for i in 0..rows {
        let g = &got[i * w..(i + 1) * w];
        let j = (0..rows).min_by(|&a, &b| {
            let da: f32 = want[a * w..(a + 1) * w]
                .iter()
                .zip(g)
                .map(|(x, y)| (x - y).abs())
                .sum();
            let db: f32 = want[b * w..(b + 1) * w]
                .iter()
                .zip(g)
                .map(|(x, y)| (x - y).abs())
                .sum();
            da.total_cmp(&db)
        })?;
        if used[j] {
            return None;
        }
        used[j] = true;
        p.push(j);
    }
    Some(p)
}

fn max_errs(want: &[f32], got: &[f32]) -> (f32, f32) {
    let max_ref = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let max_abs = want.iter().zip(got).fold(0.0f32, |m, (a, b)| {
        let e = (a - b).abs();
        if e.is_nan() { f32::INFINITY } else { m.max(e) }
    });
    (max_abs, max_ref)
}

impl Row {
    /// `max_abs / max(|expected|)` (0 for an all-zero reference matched exactly).
    pub fn rel(&self) -> f32 {
        if self.exact {
            self.max_abs
        } else if self.max_ref > 0.0 {
            self.max_abs / self.max_ref
        } else {
            self.max_abs
        }
    }

    /// Above tolerance (`tol` relative; exact rows: any difference; NaN always fails).
    pub fn fails(&self, tol: f32) -> bool {
        if self.exact {
            self.max_abs != 0.0
        } else {
            let r = self.rel();
            r.is_nan() || r > tol
        }
    }
}

/// Runs every frame of `dir/inputs.safetensors` through the perception graph (weights from
/// `weights`, or generated from the config's seed) and compares with `dir/expected.safetensors`.
pub fn run_parity(cfg: &Config, weights: Option<&Path>, dir: &Path) -> Result<Vec<Row>, String> {
    let mut g = load_graph(cfg, weights)?;
    run_parity_dump(cfg, &mut g.perception, dir, None)
}

/// [`run_parity`] on an already loaded graph, optionally writing every Rust output
/// (`f{k}.{name}`) to `dump`.
pub fn run_parity_dump(
    cfg: &Config,
    model: &mut Perception,
    dir: &Path,
    dump: Option<&Path>,
) -> Result<Vec<Row>, String> {
    let mut dumped: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    let inputs = read_safetensors(&dir.join("inputs.safetensors"))?;
    let expected = read_safetensors(&dir.join("expected.safetensors"))?;
    let layout = model.layout().clone();
    let mut buf = vec![0.0f32; layout.total_len()];
    let mut rows = Vec::new();
    let get = |k: &str| {
        inputs
            .get(k)
            .ok_or_else(|| format!("inputs.safetensors lacks `{k}`"))
    };
    let mut frame = 0;
    while inputs.contains_key(&format!("f{frame}.images")) {
        let images = get(&format!("f{frame}.images"))?;
        let proj = get(&format!("f{frame}.projection"))?;
        let l2g = get(&format!("f{frame}.lidar2global"))?;
        let ts = get(&format!("f{frame}.timestamp"))?;
        let input = PerceptionInput {
            images: &images.f32,
            projection: &proj.f32,
            lidar2global: &l2g.f32,
            timestamp: ts.f64[0],
        };
        {
            let mut out = layout.split(&mut buf).map_err(|e| e.to_string())?;
            model.forward(&input, &mut out).map_err(|e| e.to_string())?;
        }
        let out = layout.split(&mut buf).map_err(|e| e.to_string())?;
        // Row permutations of the det / map queries (from the final anchors), used only if a
        // tensor of that group fails as is.
        let mut perms: HashMap<&str, Option<Vec<usize>>> = HashMap::new();
        for (group, key, rows) in [
            ("det", "det.anchor", cfg.model.det_queries),
            ("map", "map.polylines", cfg.model.map_queries),
        ] {
            let want = expected
                .get(&format!("f{frame}.{key}"))
                .ok_or_else(|| format!("expected lacks f{frame}.{key}"))?;
            let got = out.get(key).ok_or_else(|| format!("no output `{key}`"))?;
            perms.insert(
                group,
                row_perm(&want.f32, got, rows)
                    .filter(|p| p.iter().enumerate().any(|(i, &j)| i != j)),
            );
        }
        for name in OUTPUT_NAMES {
            let key = format!("f{frame}.{name}");
            let want = expected
                .get(&key)
                .ok_or_else(|| format!("expected.safetensors lacks `{key}`"))?;
            let got = out.get(name).ok_or_else(|| format!("no output `{name}`"))?;
            let entry = layout
                .entry(name)
                .ok_or_else(|| format!("no layout entry `{name}`"))?;
            if want.f32.len() != got.len() || want.shape.iter().product::<usize>() != entry.len {
                return Err(format!(
                    "{key}: expected shape {:?}, Rust layout {:?}",
                    want.shape, entry.shape
                ));
            }
            if dump.is_some() {
                dumped.push((
                    key.clone(),
                    entry.shape.clone(),
                    got.iter().flat_map(|v| v.to_le_bytes()).collect(),
                ));
            }
            let (mut max_abs, max_ref) = max_errs(&want.f32, got);
            let mut permuted = Vec::new();
            let tol = 1e-4 * max_ref;
            let group = query_axis(name).filter(|_| max_abs > tol);
            if let Some((group, layered)) = group
                && let Some(Some(p)) = perms.get(group)
            {
                // Align expected rows: aligned[.., i, ..] = want[.., p[i], ..].
                let rows = p.len();
                let (layers, first) = if layered { (entry.shape[0], 1) } else { (1, 0) };
                let w = entry.len / layers / rows;
                let mut aligned = want.f32.clone();
                for l in first..layers {
                    for (i, &j) in p.iter().enumerate() {
                        let (dst, src) = ((l * rows + i) * w, (l * rows + j) * w);
                        aligned[dst..dst + w].copy_from_slice(&want.f32[src..src + w]);
                    }
                }
                max_abs = max_errs(&aligned, got).0;
                permuted = p
                    .iter()
                    .enumerate()
                    .filter(|(i, j)| i != *j)
                    .map(|(i, _)| i)
                    .collect();
            }
            rows.push(Row {
                name: key,
                max_abs,
                max_ref,
                permuted,
                exact: false,
            });
        }
        frame += 1;
    }
    if frame == 0 {
        return Err("inputs.safetensors holds no frame (`f0.images`)".into());
    }
    if let Some(path) = dump {
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = dumped
            .iter()
            .map(|(n, s, b)| {
                safetensors::tensor::TensorView::new(Dtype::F32, s.clone(), b)
                    .map(|v| (n.clone(), v))
                    .map_err(|e| e.to_string())
            })
            .collect::<Result<_, _>>()?;
        safetensors::tensor::serialize_to_file(views, None, path).map_err(|e| e.to_string())?;
    }
    Ok(rows)
}

/// Prints the table; returns the number of tensors above `tol` (relative to max |expected|).
pub fn print_rows(rows: &[Row], tol: f32) -> usize {
    println!(
        "{:<28} {:>12} {:>12} {:>10}",
        "tensor", "max|exp|", "max abs err", "rel"
    );
    let mut bad = 0;
    for r in rows {
        let flag = if r.fails(tol) {
            bad += 1;
            "  FAIL"
        } else {
            ""
        };
        let note = if r.permuted.is_empty() {
            String::new()
        } else {
            format!(
                "  (rows {:?} reordered by a top-k near-tie; compared after alignment)",
                r.permuted
            )
        };
        println!(
            "{:<28} {:>12.4e} {:>12.3e} {:>10.2e}{flag}{note}",
            r.name,
            r.max_ref,
            r.max_abs,
            r.rel()
        );
    }
    bad
}
