//! The perception parity comparison: runs the Rust perception graph over the frames of
//! `tests/reference/export.py`'s fixtures and compares every exported key (outputs and the
//! per-layer `dbg.*` intermediates), aligning rows only where a top-k near-tie reordered them
//! (reported by name).

use std::collections::HashMap;
use std::path::Path;

use aligndrive_config::Config;
use aligndrive_model::perception::{OUTPUT_NAMES, Perception, PerceptionInput, PerceptionTrace};
use safetensors::tensor::Dtype;

use crate::fixtures::{FixtureTensor, read_safetensors};
use crate::graph::load_graph;

/// One compared tensor.
pub struct Row {
    /// `f{k}.<name>`.
    pub name: String,
    /// Largest absolute difference.
    pub max_abs: f32,
    /// Largest |expected|.
    pub max_ref: f32,
    /// `(selection, rows)`: rows a top-k near-tie ordered differently, compared after aligning
    /// them (reported by name, never silently); empty when compared as is.
    pub permuted: Vec<(String, Vec<usize>)>,
    /// Indices / flags: must match exactly (`max_abs` is the largest difference).
    pub exact: bool,
}

/// The `features` output (channels-last, level-major) re-laid as the reference exports it: per
/// camera, per level `[C, H_l, W_l]`, back to back.
pub fn features_channels_first(
    geometry: &aligndrive_nn::FeatureGeometry,
    data: &[f32],
) -> Vec<f32> {
    let mut out = vec![0.0f32; geometry.len()];
    let mut off = 0;
    for cam in 0..geometry.num_cams() {
        for (l, &(h, w)) in geometry.levels().iter().enumerate() {
            let n = geometry.channels() * h * w;
            geometry.read_chw(data, cam, l, &mut out[off..off + n]);
            off += n;
        }
    }
    out
}

/// The row group of an output: the tensor whose rows define the order (`det.anchor` for the
/// det queries, `map.anchor`, the fusion selections per layer) and whether it is per layer
/// (`[L−1, rows, ..]`).
pub(crate) fn row_group(name: &str) -> Option<(&'static str, bool)> {
    match name {
        "features" | "fusion.temp_valid" => None,
        n if n.starts_with("det.") => Some(("det.anchor", false)),
        n if n.starts_with("map.") => Some(("map.anchor", false)),
        n if n.starts_with("fusion.agent_") => Some(("fusion.agent_feat", true)),
        n if n.starts_with("fusion.map_") => Some(("fusion.map_feat", true)),
        n if n.starts_with("fusion.temp_") => Some(("fusion.temp_feat", false)),
        _ => None,
    }
}

/// The row group of a per-layer intermediate and whether it holds row indices of that group:
/// every det tensor after the layer-0 bank update (the update fixes the row order for the rest
/// of the frame) follows `det.anchor`'s rows, the cache its first T rows; layer 0's refine
/// outputs precede the update (learned order, no group).
fn dbg_group(name: &str) -> Option<(&'static str, bool)> {
    let rest = name.strip_prefix("dbg.")?;
    match rest {
        "bank.dt" | "bank.temp_conf" => None,
        "bank.temp_anchor" => Some(("det.anchor", false)),
        "temp_idx" => Some(("det.anchor", true)),
        r if r.ends_with(".fusion.agent_idx") => Some(("det.anchor", true)),
        r if r.ends_with(".fusion.map_idx") => Some(("map.anchor", true)),
        r if r.starts_with("l0.det.") && !r.ends_with(".embed") => None,
        r if r.contains(".det.") => Some(("det.anchor", false)),
        r if r.contains(".map.") => Some(("map.anchor", false)),
        _ => None,
    }
}

/// `p` with `got[i] ≈ want[p[i]]` (nearest row), if it is a bijection other than the identity.
pub(crate) fn row_perm(want: &[f32], got: &[f32], rows: usize) -> Option<Vec<usize>> {
    let w = want.len() / rows.max(1);
    let mut p = Vec::with_capacity(rows);
    let mut used = vec![false; rows];
    let dist = |a: usize, g: &[f32]| -> f32 {
        want[a * w..(a + 1) * w]
            .iter()
            .zip(g)
            .map(|(x, y)| (x - y).abs())
            .sum()
    };
    for i in 0..rows {
        let g = &got[i * w..(i + 1) * w];
        let j = (0..rows).min_by(|&a, &b| dist(a, g).total_cmp(&dist(b, g)))?;
        if used[j] {
            return None;
        }
        used[j] = true;
        p.push(j);
    }
    p.iter().enumerate().any(|(i, &j)| i != j).then_some(p)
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
    run_parity_dump(&mut g.perception, dir, None)
}

/// The frame inputs of `f{frame}` in `inputs`, if that frame exists.
pub fn frame_input(
    inputs: &HashMap<String, FixtureTensor>,
    frame: usize,
) -> Result<Option<PerceptionInput<'_>>, String> {
    if !inputs.contains_key(&format!("f{frame}.images")) {
        return Ok(None);
    }
    let get = |k: String| {
        inputs
            .get(&k)
            .ok_or_else(|| format!("inputs.safetensors lacks `{k}`"))
    };
    Ok(Some(PerceptionInput {
        images: &get(format!("f{frame}.images"))?.f32,
        projection: &get(format!("f{frame}.projection"))?.f32,
        lidar2global: &get(format!("f{frame}.lidar2global"))?.f32,
        timestamp: get(format!("f{frame}.timestamp"))?.f64[0],
    }))
}

/// [`run_parity`] on an already loaded graph, optionally writing every Rust output
/// (`f{k}.{name}`) to `dump`. Every key of `expected.safetensors` must be an output of a frame
/// that ran (a key exported but not compared is an error), and every output must be there.
pub fn run_parity_dump(
    model: &mut Perception,
    dir: &Path,
    dump: Option<&Path>,
) -> Result<Vec<Row>, String> {
    let mut dumped: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    let inputs = read_safetensors(&dir.join("inputs.safetensors"))?;
    let expected = read_safetensors(&dir.join("expected.safetensors"))?;
    let layout = model.layout().clone();
    let geometry = model.feature_geometry().clone();
    let mut buf = vec![0.0f32; layout.total_len()];
    let mut rows = Vec::new();
    let mut compared = std::collections::HashSet::new();
    let mut trace = PerceptionTrace::default();
    let mut frame = 0;
    while let Some(input) = frame_input(&inputs, frame)? {
        {
            let mut out = layout.split(&mut buf).map_err(|e| e.to_string())?;
            model
                .forward_traced(&input, &mut out, &mut trace)
                .map_err(|e| e.to_string())?;
        }
        let out = layout.split(&mut buf).map_err(|e| e.to_string())?;
        let want = |name: &str| {
            let key = format!("f{frame}.{name}");
            expected
                .get(&key)
                .ok_or_else(|| format!("expected.safetensors lacks `{key}`"))
        };
        // Per row group (and layer): the alignment its reference tensor implies, used only if
        // a tensor of that group fails as is.
        let mut perms: HashMap<&str, Vec<Option<Vec<usize>>>> = HashMap::new();
        for name in OUTPUT_NAMES {
            let Some((group, layered)) = row_group(name) else {
                continue;
            };
            if group != name {
                continue;
            }
            let entry = layout
                .entry(name)
                .ok_or_else(|| format!("no layout entry `{name}`"))?;
            let (layers, n) = if layered {
                (entry.shape[0], entry.shape[1])
            } else {
                (1, entry.shape[0])
            };
            let (w, g) = (&want(name)?.f32, out.get(name).unwrap_or_default());
            if w.len() != g.len() {
                continue;
            }
            let per = entry.len / layers.max(1);
            perms.insert(
                group,
                (0..layers)
                    .map(|l| row_perm(&w[l * per..(l + 1) * per], &g[l * per..(l + 1) * per], n))
                    .collect(),
            );
        }
        for name in OUTPUT_NAMES {
            let key = format!("f{frame}.{name}");
            let want = want(name)?;
            let got = out.get(name).ok_or_else(|| format!("no output `{name}`"))?;
            // The sample holds the features channels-last and level-major (the sampler's
            // layout); the reference exports them as the official per camera, per level
            // `[C, H_l, W_l]`: compare (and dump) them in the reference's layout.
            let relaid;
            let got = if name == "features" {
                relaid = features_channels_first(&geometry, got);
                &relaid[..]
            } else {
                got
            };
            let entry = layout
                .entry(name)
                .ok_or_else(|| format!("no layout entry `{name}`"))?;
            if want.shape != entry.shape {
                return Err(format!(
                    "{key}: expected shape {:?}, Rust layout {:?}",
                    want.shape, entry.shape
                ));
            }
            compared.insert(key.clone());
            if dump.is_some() {
                dumped.push((
                    key.clone(),
                    entry.shape.clone(),
                    got.iter().flat_map(|v| v.to_le_bytes()).collect(),
                ));
            }
            let (mut max_abs, max_ref) = max_errs(&want.f32, got);
            let mut permuted = Vec::new();
            let group = row_group(name).filter(|_| max_abs > 1e-4 * max_ref);
            if let Some((group, layered)) = group
                && let Some(layer_perms) = perms.get(group)
                && layer_perms.iter().any(Option::is_some)
            {
                // aligned[l, i, ..] = want[l, p_l[i], ..].
                let layers = if layered { entry.shape[0] } else { 1 };
                let per = entry.len / layers.max(1);
                let mut aligned = want.f32.clone();
                for (l, p) in layer_perms.iter().enumerate() {
                    let Some(p) = p else { continue };
                    let w = per / p.len();
                    for (i, &j) in p.iter().enumerate() {
                        let (dst, src) = (l * per + i * w, l * per + j * w);
                        aligned[dst..dst + w].copy_from_slice(&want.f32[src..src + w]);
                    }
                    let moved: Vec<usize> = p
                        .iter()
                        .enumerate()
                        .filter(|(i, j)| i != *j)
                        .map(|(i, _)| i)
                        .collect();
                    let sel = if layered {
                        format!("{group}[layer {}]", l + 1)
                    } else {
                        group.to_string()
                    };
                    permuted.push((sel, moved));
                }
                max_abs = max_errs(&aligned, got).0;
            }
            rows.push(Row {
                name: key,
                max_abs,
                max_ref,
                permuted,
                exact: false,
            });
        }
        // Per-layer intermediates (`dbg.*`, exported by `export.py --debug`): when the file has
        // any for this frame, every one Rust records must be there.
        let prefix = format!("f{frame}.dbg.");
        if expected.keys().any(|k| k.starts_with(&prefix)) {
            for e in trace.entries() {
                let key = format!("f{frame}.{}", e.name);
                let want = expected.get(&key).ok_or_else(|| {
                    format!("expected.safetensors lacks `{key}` (Rust records it)")
                })?;
                if want.f32.len() != e.data.len() {
                    return Err(format!(
                        "{key}: expected {} values (shape {:?}), Rust {}",
                        want.f32.len(),
                        want.shape,
                        e.data.len()
                    ));
                }
                compared.insert(key.clone());
                if dump.is_some() {
                    dumped.push((
                        key.clone(),
                        want.shape.clone(),
                        e.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                    ));
                }
                let (mut max_abs, max_ref) = max_errs(&want.f32, &e.data);
                let mut permuted = Vec::new();
                let fails = if e.exact {
                    max_abs != 0.0
                } else {
                    max_abs > 1e-4 * max_ref
                };
                if fails
                    && let Some((group, index)) = dbg_group(&e.name)
                    && let Some(Some(p)) = perms.get(group).and_then(|v| v.first())
                {
                    let n = want.shape.first().copied().unwrap_or(0);
                    if index {
                        // A Rust row v is the reference's row p[v].
                        let mapped: Vec<f32> = e
                            .data
                            .iter()
                            .map(|&v| p.get(v as usize).map_or(f32::NAN, |&j| j as f32))
                            .collect();
                        max_abs = max_errs(&want.f32, &mapped).0;
                        let moved = e
                            .data
                            .iter()
                            .enumerate()
                            .filter(|&(_, &v)| p.get(v as usize) != Some(&(v as usize)))
                            .map(|(k, _)| k)
                            .collect();
                        permuted.push((group.to_string(), moved));
                    } else if n > 0 && n <= p.len() && p[..n].iter().all(|&j| j < n) {
                        let w = want.f32.len() / n;
                        let mut aligned = want.f32.clone();
                        for (i, &j) in p[..n].iter().enumerate() {
                            aligned[i * w..(i + 1) * w]
                                .copy_from_slice(&want.f32[j * w..(j + 1) * w]);
                        }
                        max_abs = max_errs(&aligned, &e.data).0;
                        let moved = (0..n).filter(|&i| p[i] != i).collect();
                        permuted.push((group.to_string(), moved));
                    }
                }
                rows.push(Row {
                    name: key,
                    max_abs,
                    max_ref,
                    permuted,
                    exact: e.exact,
                });
            }
        }
        frame += 1;
    }
    if frame == 0 {
        return Err("inputs.safetensors holds no frame (`f0.images`)".into());
    }
    let mut extra: Vec<&String> = expected.keys().filter(|k| !compared.contains(*k)).collect();
    if !extra.is_empty() {
        extra.sort();
        return Err(format!(
            "expected.safetensors exports {} key(s) the Rust side does not compare: {extra:?}",
            extra.len()
        ));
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

/// The table of `rows` and the number of tensors above `tol` (relative to max |expected|).
pub fn format_rows(rows: &[Row], tol: f32) -> (String, usize) {
    let mut t =
        aligndrive_table::TextTable::plain(["tensor", "max|exp|", "max abs err", "rel", ""])
            .right_from(1);
    t.set_align(4, aligndrive_table::Align::Left);
    let mut bad = 0;
    for r in rows {
        let mut flag = if r.fails(tol) {
            bad += 1;
            "FAIL".to_owned()
        } else {
            String::new()
        };
        for (sel, moved) in &r.permuted {
            flag.push_str(&format!(
                " (near-tie in {sel}: rows {moved:?} reordered; compared after alignment)"
            ));
        }
        t.row([
            r.name.clone(),
            format!("{:.4e}", r.max_ref),
            format!("{:.3e}", r.max_abs),
            format!("{:.2e}", r.rel()),
            flag.trim_start().to_owned(),
        ]);
    }
    (t.to_string(), bad)
}
