//! Inputs of the planning stages (drive path, longitudinal head, selection) for a sequence of
//! calls: the torch reference's (`tests/reference/bench_planning.py --inputs-out`, so both
//! sides of `bench_planning` run on the same tensors) or seeded synthetic ones of the config's
//! shapes (Rust alone).
//!
//! The file's keys: `image_wh`, `features.l{lvl}` `[Ncam, C, H_l, W_l]` (one set shared by every
//! call), and per call `k`: `f{k}.dp.<name>` (the drive path's inputs as
//! `export_drive_path.py` names them, `timestamp` f64), `f{k}.long.<name>` (the longitudinal
//! head's, as `export_longitudinal.py` names them) and `f{k}.sel.<name>` (the selection's).

use std::collections::HashMap;
use std::path::Path;

use aligndrive_config::Config;
use aligndrive_config::model::FPN_LEVELS;
use aligndrive_model::drive_path::{DrivePathInputs, FusionInputs};
use aligndrive_model::longitudinal::{BOX_DIM, LongitudinalInputs};
use aligndrive_model::selection::{SelectionInputs, Selector, light_state_from_f32};
use aligndrive_nn::FeatureGeometry;

use crate::fixtures::read_safetensors;
use crate::precision::{SplitMix, network_projection};

/// The drive path's inputs as `export_drive_path.py` names them (also read per call here as
/// `f{k}.dp.<name>`, with `ego.speed` beside them), besides the timestamp.
pub const DRIVE_PATH_INPUTS: [&str; 14] = [
    "projection",
    "fusion.agent_feat",
    "fusion.agent_embed",
    "fusion.agent_dist",
    "fusion.map_feat",
    "fusion.map_embed",
    "fusion.map_dist",
    "fusion.temp_feat",
    "fusion.temp_embed",
    "fusion.temp_dist",
    "fusion.temp_valid",
    "nav.command",
    "nav.tp_near",
    "nav.tp_far",
];

/// The longitudinal head's inputs as `export_longitudinal.py` names them (`f{k}.long.<name>`
/// here).
pub const LONGITUDINAL_INPUTS: [&str; 9] = [
    "det.anchor",
    "det.cls",
    "det.traj",
    "map.anchor",
    "map.cls",
    "map.final_feat",
    "map.final_embed",
    "path.step",
    "path.mode_feat",
];

/// The selection's inputs (`f{k}.sel.<name>`).
const SEL_NAMES: [&str; 9] = [
    "mode_logits",
    "candidates",
    "scores",
    "drive_paths",
    "agent_corners",
    "agent_confidence",
    "agent_class",
    "light_state",
    "ego_speed",
];

/// One call's inputs, owned.
#[derive(Clone, Debug, Default)]
pub struct PlanningCall {
    /// `dp.<name>`, `long.<name>` and (from the torch file) `sel.<name>` → values.
    tensors: HashMap<String, Vec<f32>>,
    /// Camera time (s), 0.1 s apart.
    pub timestamp: f64,
}

/// The planning inputs of `calls.len()` consecutive calls.
#[derive(Clone, Debug)]
pub struct PlanningInputs {
    /// The FPN geometry of the config.
    pub geometry: FeatureGeometry,
    /// The FPN maps in the perception sample's layout (channels-last, level-major), shared by
    /// every call.
    pub maps: Vec<f32>,
    /// Network input `(width, height)`.
    pub image_wh: (f32, f32),
    /// Per call.
    pub calls: Vec<PlanningCall>,
}

/// The selection of `cfg` at the sizes its stage runs (`[selection]`, the longitudinal head's
/// modes, speeds, steps and top-k agents).
pub fn selector(cfg: &Config) -> Result<Selector, String> {
    Selector::new(
        &cfg.selection,
        aligndrive_contracts::layout::selection_dims(cfg),
    )
    .map_err(|e| e.to_string())
}

fn geometry(cfg: &Config) -> FeatureGeometry {
    let m = &cfg.model;
    let levels: Vec<(usize, usize)> = (0..FPN_LEVELS).map(|l| m.level_hw(l)).collect();
    FeatureGeometry::new(m.cameras, m.embed_dims, &levels)
}

impl PlanningInputs {
    /// Reads `bench_planning.py`'s `--inputs-out` file, written for `cfg`.
    pub fn read(path: &Path, cfg: &Config) -> Result<Self, String> {
        let mut t = read_safetensors(path)?;
        let mut take = |k: &str| {
            t.remove(k)
                .ok_or_else(|| format!("{}: no `{k}`", path.display()))
        };
        let geometry = geometry(cfg);
        let mut maps = vec![0.0; geometry.len()];
        let m = &cfg.model;
        for l in 0..FPN_LEVELS {
            let level = take(&format!("features.l{l}"))?.f32;
            let (h, w) = m.level_hw(l);
            let n = m.embed_dims * h * w;
            if level.len() != m.cameras * n {
                return Err(format!(
                    "{}: features.l{l} has {} values, the config needs {}",
                    path.display(),
                    level.len(),
                    m.cameras * n
                ));
            }
            for cam in 0..m.cameras {
                geometry.write_chw(&mut maps, cam, l, &level[cam * n..(cam + 1) * n]);
            }
        }
        let wh = take("image_wh")?.f32;
        let image_wh = match wh[..] {
            [w, h] => (w, h),
            _ => return Err(format!("{}: image_wh is not [w, h]", path.display())),
        };
        let mut calls = Vec::new();
        loop {
            let k = calls.len();
            let Ok(ts) = take(&format!("f{k}.dp.timestamp")) else {
                break;
            };
            let mut call = PlanningCall {
                tensors: HashMap::new(),
                timestamp: ts.f64.first().copied().unwrap_or(f64::NAN),
            };
            let groups = [
                ("dp", &DRIVE_PATH_INPUTS[..]),
                ("dp", &["ego.speed"][..]),
                ("long", &LONGITUDINAL_INPUTS[..]),
                ("sel", &SEL_NAMES[..]),
            ];
            for (group, names) in groups {
                for n in names {
                    let key = format!("{group}.{n}");
                    let v = take(&format!("f{k}.{key}"))?.f32;
                    call.tensors.insert(key, v);
                }
            }
            calls.push(call);
        }
        if calls.is_empty() {
            return Err(format!("{}: no call f0", path.display()));
        }
        Ok(Self {
            geometry,
            maps,
            image_wh,
            calls,
        })
    }

    /// `n` calls of seeded synthetic inputs at `cfg`'s shapes (no `sel.*`: select on the
    /// longitudinal head's own outputs): noise maps and `fusion.*` rows (no det memory in call
    /// 0), the official rig's projection, the commands and route points of
    /// `export_drive_path.py`; detections around the ego (log sizes of a car, logits in
    /// [-4, 2)), map polylines, gently curving 2 m drive paths.
    pub fn synthetic(cfg: &Config, n: usize) -> Result<Self, String> {
        let m = &cfg.model;
        let (c, fl, fa, fm) = (
            m.embed_dims,
            m.decoder_layers.saturating_sub(1),
            m.plan_num_det,
            m.plan_num_map,
        );
        let l = &cfg.longitudinal;
        let (na, nm, modes, t) = (m.det_queries, m.map_queries, l.modes, l.path_points);
        let mut rng = SplitMix(0x9a7_2026);
        let mut noise = |len: usize, lo: f32, hi: f32| -> Vec<f32> {
            (0..len).map(|_| rng.uniform(lo, hi)).collect()
        };
        let geometry = geometry(cfg);
        let maps = noise(geometry.len(), -2.0, 2.0);
        let projection = network_projection(cfg)?;
        let tp = [([1.5, 12.0], [-3.0, 45.0]), ([1.3, 11.2], [-3.2, 44.1])];
        let calls = (0..n)
            .map(|k| {
                let mut v: HashMap<String, Vec<f32>> = HashMap::new();
                let mut put = |name: &str, x: Vec<f32>| {
                    v.insert(name.to_string(), x);
                };
                put("dp.projection", projection.clone());
                put("dp.fusion.agent_feat", noise(fl * fa * c, -2.0, 2.0));
                put("dp.fusion.agent_embed", noise(fl * fa * c, -2.0, 2.0));
                put("dp.fusion.agent_dist", noise(fl * fa, 0.0, 40.0));
                put("dp.fusion.map_feat", noise(fl * fm * c, -2.0, 2.0));
                put("dp.fusion.map_embed", noise(fl * fm * c, -2.0, 2.0));
                put("dp.fusion.map_dist", noise(fl * fm, 0.0, 30.0));
                put("dp.fusion.temp_feat", noise(fa * c, -2.0, 2.0));
                put("dp.fusion.temp_embed", noise(fa * c, -2.0, 2.0));
                put("dp.fusion.temp_dist", noise(fa, 0.0, 40.0));
                put("dp.fusion.temp_valid", vec![if k == 0 { 0.0 } else { 1.0 }]);
                put("dp.nav.command", vec![if k % 2 == 0 { 2.0 } else { 4.0 }]);
                let (near, far) = tp[k % 2];
                put("dp.nav.tp_near", near.to_vec());
                put("dp.nav.tp_far", far.to_vec());
                put("dp.ego.speed", vec![4.2 + 0.1 * k as f32]);
                let mut anchor = vec![0.0f32; na * BOX_DIM];
                for row in anchor.chunks_exact_mut(BOX_DIM) {
                    let yaw = noise(1, -3.1, 3.1)[0];
                    let xy = noise(2, -30.0, 30.0);
                    row[..8].copy_from_slice(&[
                        xy[0],
                        xy[1].abs(),
                        -1.0,
                        4.5f32.ln(),
                        1.9f32.ln(),
                        1.6f32.ln(),
                        yaw.sin(),
                        yaw.cos(),
                    ]);
                }
                put("long.det.anchor", anchor);
                put("long.det.cls", noise(na * m.det_classes, -4.0, 2.0));
                put(
                    "long.det.traj",
                    noise(na * aligndrive_model::perception::TRAJ_STEPS * 2, -0.3, 0.3),
                );
                put("long.map.anchor", noise(nm * m.map_points * 2, -20.0, 20.0));
                put("long.map.cls", noise(nm * m.map_classes, -2.0, 2.0));
                put("long.map.final_feat", noise(nm * c, -2.0, 2.0));
                put("long.map.final_embed", noise(nm * c, -2.0, 2.0));
                let mut paths = vec![0.0f32; modes * 2 * t];
                for (mi, p) in paths.chunks_exact_mut(2 * t).enumerate() {
                    let kappa = 0.04 * (mi as f32 - modes as f32 / 2.0);
                    for (s, step) in p.chunks_exact_mut(2).enumerate() {
                        let th = kappa * (s as f32 + 0.5);
                        step.copy_from_slice(&[2.0 * th.sin(), 2.0 * th.cos()]);
                    }
                }
                put("long.path.step", paths);
                put("long.path.mode_feat", noise(modes * c, -2.0, 2.0));
                PlanningCall {
                    tensors: v,
                    timestamp: 0.1 * k as f64,
                }
            })
            .collect();
        let image_wh = (m.image_width as f32, m.image_height as f32);
        Ok(Self {
            geometry,
            maps,
            image_wh,
            calls,
        })
    }

    /// Call `k`'s drive-path inputs (the shared maps viewed in place).
    pub fn drive_path(&self, k: usize) -> Result<DrivePathInputs<'_>, String> {
        let call = self
            .calls
            .get(k)
            .ok_or_else(|| format!("no call {k} (of {})", self.calls.len()))?;
        let t = |n: &str| call.get(&format!("dp.{n}"));
        let features = self
            .geometry
            .view(&self.maps)
            .ok_or("the maps do not match the FPN geometry")?;
        let pair = |n: &str| -> Result<[f32; 2], String> {
            match t(n)? {
                [x, y] => Ok([*x, *y]),
                v => Err(format!("dp.{n} has {} values, expected 2", v.len())),
            }
        };
        let command = t("nav.command")?.first().copied().unwrap_or(f32::NAN);
        if !(command >= 0.0 && command.fract() == 0.0) {
            return Err(format!("dp.nav.command {command} is not a command index"));
        }
        Ok(DrivePathInputs {
            features,
            projection: t("projection")?,
            image_wh: self.image_wh,
            fusion: FusionInputs {
                agent_feat: t("fusion.agent_feat")?,
                agent_embed: t("fusion.agent_embed")?,
                agent_dist: t("fusion.agent_dist")?,
                map_feat: t("fusion.map_feat")?,
                map_embed: t("fusion.map_embed")?,
                map_dist: t("fusion.map_dist")?,
                temp_feat: t("fusion.temp_feat")?,
                temp_embed: t("fusion.temp_embed")?,
                temp_dist: t("fusion.temp_dist")?,
                temp_valid: t("fusion.temp_valid")?.first().is_some_and(|&v| v > 0.5),
            },
            command: command as usize,
            tp_near: pair("nav.tp_near")?,
            tp_far: pair("nav.tp_far")?,
            timestamp: call.timestamp,
        })
    }
}

impl PlanningCall {
    fn get(&self, key: &str) -> Result<&[f32], String> {
        self.tensors
            .get(key)
            .map(Vec::as_slice)
            .ok_or_else(|| format!("the planning inputs lack `{key}`"))
    }

    /// The longitudinal head's inputs.
    pub fn longitudinal(&self) -> Result<LongitudinalInputs<'_>, String> {
        let t = |n: &str| self.get(&format!("long.{n}"));
        Ok(LongitudinalInputs {
            det_anchor: t("det.anchor")?,
            det_cls: t("det.cls")?,
            det_traj: t("det.traj")?,
            map_anchor: t("map.anchor")?,
            map_cls: t("map.cls")?,
            map_feat: t("map.final_feat")?,
            map_embed: t("map.final_embed")?,
            drive_paths: t("path.step")?,
            mode_feature: t("path.mode_feat")?,
        })
    }

    /// The selection's inputs (not stuck) where the call holds them (the torch file), `None`
    /// for synthetic calls.
    pub fn selection(&self) -> Result<Option<SelectionInputs<'_>>, String> {
        if !self.tensors.contains_key("sel.candidates") {
            return Ok(None);
        }
        let t = |n: &str| self.get(&format!("sel.{n}"));
        let scalar = |n: &str| -> Result<f32, String> {
            t(n)?
                .first()
                .copied()
                .ok_or_else(|| format!("sel.{n} is empty"))
        };
        Ok(Some(SelectionInputs {
            mode_logits: t("mode_logits")?,
            candidates: t("candidates")?,
            scores: t("scores")?,
            drive_paths: t("drive_paths")?,
            agent_corners: t("agent_corners")?,
            agent_confidence: t("agent_confidence")?,
            agent_class: t("agent_class")?,
            light_state: light_state_from_f32(scalar("light_state")?).map_err(|e| e.to_string())?,
            ego_speed: scalar("ego_speed")?,
            is_stuck: false,
        }))
    }

    /// `dp.ego.speed` (m/s), for selecting on the head's own outputs.
    pub fn ego_speed(&self) -> Result<f32, String> {
        self.get("dp.ego.speed")?
            .first()
            .copied()
            .ok_or_else(|| "dp.ego.speed is empty".into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aligndrive_config::TINY_TOML;

    #[test]
    fn synthetic_calls_have_every_input_at_the_config_shapes() {
        let cfg = Config::from_toml_str(TINY_TOML, "tiny").expect("tiny");
        let p = PlanningInputs::synthetic(&cfg, 2).expect("synthetic");
        let d = p.drive_path(1).expect("drive path");
        assert!(d.fusion.temp_valid && d.command == 4);
        assert!(p.drive_path(0).is_ok_and(|d| !d.fusion.temp_valid));
        let l = p.calls[0].longitudinal().expect("longitudinal");
        assert_eq!(l.det_anchor.len(), cfg.model.det_queries * BOX_DIM);
        assert_eq!(
            l.drive_paths.len(),
            cfg.longitudinal.modes * 2 * cfg.longitudinal.path_points
        );
        assert!(p.calls[0].selection().expect("no error").is_none());
        let e = p.drive_path(2).unwrap_err();
        assert!(e.contains("no call 2"), "{e}");
    }
}
