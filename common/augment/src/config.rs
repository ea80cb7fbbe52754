//! [`AugmentConfig`]: which augmentation runs ([`Algorithm`]: the official training-time
//! augmentation by default, the paper's Algorithms 1 and 2 on request), the official one's
//! parameters ([`OfficialConfig`], the `[official]` table) and the paper's hyperparameters with
//! its presets.
//!
//! The paper's table (appendix, "Dataset-specific hyperparameters") fixes δ = 0.5 m,
//! d_safe = 3.0 m, a 3 s horizon, and α = 0.05 (nuScenes) / 0.1 (Bench2Drive). The sampling
//! ranges for the inserted agent are not given in the paper; ours are documented per field.

use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// Which augmentation [`crate::augment_frame`] runs (TOML `algorithm = "official" | "paper"`,
/// CLI `--algorithm`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// The released code's augmentation (`generate_fake_bbox` in
    /// `projects_sp/mmdet3d_plugin/datasets/utils.py`): one virtual car in one of three
    /// geometries, corner distances, a defensive 5 Hz target ([`crate::official`]).
    #[default]
    Official,
    /// The paper's Algorithms 1 and 2 (threatening / non-threatening roles, centre distances,
    /// β scaling; [`crate::insertion`], [`crate::relabel`]).
    Paper,
}

impl FromStr for Algorithm {
    type Err = ConfigError;
    fn from_str(s: &str) -> Result<Self, ConfigError> {
        match s.to_ascii_lowercase().as_str() {
            "official" => Ok(Algorithm::Official),
            "paper" => Ok(Algorithm::Paper),
            _ => Err(ConfigError::UnknownAlgorithm(s.to_string())),
        }
    }
}

/// How the official 5 Hz proximity check times the virtual car (TOML `[official] agent_timing`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AgentTiming {
    /// As the released code: `compute_min_distance_between_vehicles(..., ego_frecy=5)` treats
    /// the car's 5 Hz track as 2 Hz, and `interpolate_traj` cumulates the (already absolute)
    /// positions before interpolating, so the checked car sits near its start, moving with a
    /// fraction of its speed. Reproduced by default; see docs/augmentation.md.
    #[default]
    Official,
    /// The car is checked where it really is at each 5 Hz step (its generated track).
    Consistent,
}

/// Parameters of the official augmentation ([`crate::official`]). The geometry tables are the
/// official constants ([`crate::official::virtual_car`]), not configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OfficialConfig {
    /// `safety_threshold` of `generate_collision_positions` (m): a checked step is safe when its
    /// corner distance is strictly above it. `_get_planning_augmentation` passes 5.0.
    pub safety_threshold_m: f32,
    /// Frames whose ego ends closer than this to where it started (straight line, m) are not
    /// valid (`valid_flag = False` when `‖trajs[-1]‖ < 5`).
    pub min_travel_m: f32,
    /// Spacing of the 2 m drive path the car is placed on (`spatial_interval_2_traj`, m).
    pub path_spacing_m: f32,
    /// Points of that path after the ego (15 at SOTA: `anchor_encoder.num_sample`). More than
    /// 9 selects the official "3 s" geometry table, fewer the "1.5 s" one.
    pub path_points: usize,
    /// Perceived agents the longitudinal head takes (`num_det`, 30 at SOTA); the fake box
    /// takes the place of the last of them.
    pub num_agents: usize,
    /// The 5 Hz proximity-check timing: the official quirk or the consistent fix.
    pub agent_timing: AgentTiming,
}

impl Default for OfficialConfig {
    fn default() -> Self {
        Self {
            safety_threshold_m: 5.0,
            min_travel_m: 5.0,
            path_spacing_m: 2.0,
            path_points: 15,
            num_agents: 30,
            agent_timing: AgentTiming::Official,
        }
    }
}

/// Hyperparameters of the augmentation. Parse with [`AugmentConfig::from_toml_str`], or start
/// from [`Preset::config`]; every field has a default (the Bench2Drive preset).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentConfig {
    /// Which augmentation runs: `official` (default) or `paper`.
    pub algorithm: Algorithm,
    /// Parameters of the official augmentation (the `[official]` table).
    pub official: OfficialConfig,
    /// Base seed; frame `i` draws from ChaCha8 seeded with `seed` on stream `frame_id`.
    pub seed: u64,
    /// Paper only. δ: frames whose ego travel over the horizon is below this are never augmented (m).
    pub displacement_threshold_m: f32,
    /// α: probability of inserting an agent into an eligible frame (both algorithms; 0.1 is
    /// also the official `augment_bbox_pro` of the longitudinal head).
    pub insert_probability: f32,
    /// Paper only. d_safe: minimum centre distance between the ego and the inserted agent (m).
    pub safe_distance_m: f32,
    /// Horizon of the check and of the labels (s); the paper uses 3 s.
    pub horizon_s: f32,
    /// Time between trajectory steps (s); 0.2 s is 5 Hz, so 3 s is 15 steps. The official
    /// algorithm needs 0.2 s (its target is the 5 Hz trajectory).
    pub step_s: f32,
    /// Probability that an inserted agent is threatening (else non-threatening).
    pub threat_probability: f32,
    /// Distance of a threatening agent's start from its waypoint on the path (m).
    pub near_range_m: [f32; 2],
    /// Distance of a non-threatening agent's start from the ego (m).
    pub far_range_m: [f32; 2],
    /// Steps at which the ego reaches a threatening agent's waypoint (inclusive, 1-based).
    pub threat_step_range: [usize; 2],
    /// Jitter of a threatening agent's arrival around the ego's own arrival (± s).
    pub threat_arrival_jitter_s: f32,
    /// Arrival time of a non-threatening agent at its waypoint (s); beyond the horizon.
    pub far_arrival_range_s: [f32; 2],
    /// Paper only. Width of the inserted agent's box (m); the official car's is U(1.5, 2.5).
    pub agent_width_m: [f32; 2],
    /// Paper only. Length of the inserted agent's box (m); the official car's is U(4.0, 5.5).
    pub agent_length_m: [f32; 2],
    /// Samples faster than this are redrawn (m/s).
    pub max_agent_speed_mps: f32,
    /// Draws per frame before the insertion is rejected (the frame stays unchanged).
    pub max_attempts: u32,
    /// Grid points on `[0, β_paper]` searched when the paper's β leaves an unsafe step.
    pub refine_grid: u32,
    /// Bisection steps refining the grid's safe β towards the unsafe one above it.
    pub refine_iters: u32,
    /// Confidence given to the inserted agent.
    pub inserted_confidence: f32,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self::bench2drive()
    }
}

/// The paper's two dataset presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    /// nuScenes: α = 0.05.
    Nuscenes,
    /// Bench2Drive: α = 0.1.
    Bench2Drive,
}

impl Preset {
    /// The preset's configuration.
    pub fn config(self) -> AugmentConfig {
        match self {
            Preset::Nuscenes => AugmentConfig::nuscenes(),
            Preset::Bench2Drive => AugmentConfig::bench2drive(),
        }
    }
}

impl FromStr for Preset {
    type Err = ConfigError;
    fn from_str(s: &str) -> Result<Self, ConfigError> {
        match s.to_ascii_lowercase().as_str() {
            "nuscenes" => Ok(Preset::Nuscenes),
            "b2d" | "bench2drive" => Ok(Preset::Bench2Drive),
            _ => Err(ConfigError::UnknownPreset(s.to_string())),
        }
    }
}

impl AugmentConfig {
    /// The paper's Bench2Drive values (α = 0.1) and our sampling ranges; the algorithm is
    /// the default ([`Algorithm::Official`]), which also uses α = 0.1.
    pub fn bench2drive() -> Self {
        Self {
            algorithm: Algorithm::Official,
            official: OfficialConfig::default(),
            seed: 0,
            displacement_threshold_m: 0.5,
            insert_probability: 0.1,
            safe_distance_m: 3.0,
            horizon_s: 3.0,
            step_s: 0.2,
            threat_probability: 0.5,
            near_range_m: [6.0, 15.0],
            far_range_m: [25.0, 40.0],
            threat_step_range: [3, 15],
            threat_arrival_jitter_s: 0.4,
            far_arrival_range_s: [4.0, 8.0],
            agent_width_m: [1.8, 2.1],
            agent_length_m: [4.2, 4.9],
            max_agent_speed_mps: 20.0,
            max_attempts: 8,
            refine_grid: 64,
            refine_iters: 24,
            inserted_confidence: 1.0,
        }
    }

    /// The paper's Algorithms 1 and 2 with the Bench2Drive values.
    pub fn paper() -> Self {
        Self {
            algorithm: Algorithm::Paper,
            ..Self::bench2drive()
        }
    }

    /// The paper's nuScenes values (α = 0.05); the rest as [`AugmentConfig::bench2drive`].
    pub fn nuscenes() -> Self {
        Self {
            insert_probability: 0.05,
            ..Self::bench2drive()
        }
    }

    /// Parses TOML (unknown keys are errors; missing keys take defaults) and validates it.
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        let cfg: AugmentConfig = toml::from_str(text)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Future steps covered by the horizon: `round(horizon_s / step_s)`.
    pub fn horizon_steps(&self) -> usize {
        (self.horizon_s / self.step_s).round().max(0.0) as usize
    }

    /// Checks every rule; the error names the field and what it must be.
    pub fn validate(&self) -> Result<(), ConfigError> {
        fn bad(field: &'static str, value: impl std::fmt::Debug, fix: &'static str) -> ConfigError {
            ConfigError::Invalid {
                field,
                value: format!("{value:?}"),
                fix,
            }
        }
        let prob = |field, p: f32| {
            if (0.0..=1.0).contains(&p) {
                Ok(())
            } else {
                Err(bad(field, p, "must be a probability in [0, 1]"))
            }
        };
        prob("insert_probability", self.insert_probability)?;
        prob("threat_probability", self.threat_probability)?;
        let nonneg = |field, v: f32| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(bad(field, v, "must be finite and >= 0"))
            }
        };
        nonneg("displacement_threshold_m", self.displacement_threshold_m)?;
        nonneg("threat_arrival_jitter_s", self.threat_arrival_jitter_s)?;
        nonneg("inserted_confidence", self.inserted_confidence)?;
        let pos = |field, v: f32| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(bad(field, v, "must be finite and > 0"))
            }
        };
        pos("safe_distance_m", self.safe_distance_m)?;
        pos("step_s", self.step_s)?;
        pos("horizon_s", self.horizon_s)?;
        pos("max_agent_speed_mps", self.max_agent_speed_mps)?;
        let ratio = self.horizon_s / self.step_s;
        if ratio < 0.5 || (ratio - ratio.round()).abs() > 1e-3 {
            return Err(bad(
                "horizon_s",
                self.horizon_s,
                "must be a whole, non-zero number of step_s (3.0 s at 0.2 s is 15 steps)",
            ));
        }
        let range = |field, r: [f32; 2]| {
            if r[0].is_finite() && r[1].is_finite() && 0.0 < r[0] && r[0] <= r[1] {
                Ok(())
            } else {
                Err(bad(field, r, "must be [lo, hi] with 0 < lo <= hi"))
            }
        };
        range("near_range_m", self.near_range_m)?;
        range("far_range_m", self.far_range_m)?;
        range("far_arrival_range_s", self.far_arrival_range_s)?;
        range("agent_width_m", self.agent_width_m)?;
        range("agent_length_m", self.agent_length_m)?;
        let [k0, k1] = self.threat_step_range;
        if k0 < 1 || k0 > k1 || k1 > self.horizon_steps() {
            return Err(bad(
                "threat_step_range",
                self.threat_step_range,
                "must be [lo, hi] with 1 <= lo <= hi <= horizon_s / step_s",
            ));
        }
        if self.max_attempts == 0 {
            return Err(bad("max_attempts", self.max_attempts, "must be >= 1"));
        }
        if self.refine_grid == 0 {
            return Err(bad("refine_grid", self.refine_grid, "must be >= 1"));
        }
        if self.algorithm == Algorithm::Official {
            self.validate_official()?;
        }
        Ok(())
    }

    fn validate_official(&self) -> Result<(), ConfigError> {
        fn bad(field: &'static str, value: impl std::fmt::Debug, fix: &'static str) -> ConfigError {
            ConfigError::Invalid {
                field,
                value: format!("{value:?}"),
                fix,
            }
        }
        if (self.step_s - crate::official::STEP_S).abs() > 1e-6 {
            return Err(bad(
                "step_s",
                self.step_s,
                "must be 0.2 with algorithm = \"official\" (its target is the 5 Hz trajectory); \
                 use algorithm = \"paper\" for other step lengths",
            ));
        }
        let o = &self.official;
        let pos = |field, v: f32| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(bad(field, v, "must be finite and > 0"))
            }
        };
        pos("official.safety_threshold_m", o.safety_threshold_m)?;
        pos("official.path_spacing_m", o.path_spacing_m)?;
        if !(o.min_travel_m.is_finite() && o.min_travel_m >= 0.0) {
            return Err(bad(
                "official.min_travel_m",
                o.min_travel_m,
                "must be finite and >= 0",
            ));
        }
        if o.path_points < crate::official::virtual_car::MIN_PATH_POINTS {
            return Err(bad(
                "official.path_points",
                o.path_points,
                "must be >= 4 (the official geometry tables place the collision point up to \
                 the 4th path point; 15 at SOTA)",
            ));
        }
        if o.num_agents == 0 {
            return Err(bad(
                "official.num_agents",
                o.num_agents,
                "must be >= 1 (30 at SOTA)",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_match_the_paper_table() {
        for cfg in [AugmentConfig::nuscenes(), AugmentConfig::bench2drive()] {
            assert_eq!(cfg.displacement_threshold_m, 0.5);
            assert_eq!(cfg.safe_distance_m, 3.0);
            assert_eq!(cfg.horizon_s, 3.0);
            assert_eq!(cfg.horizon_steps(), 15);
            cfg.validate().unwrap();
        }
        assert_eq!(AugmentConfig::nuscenes().insert_probability, 0.05);
        assert_eq!(AugmentConfig::bench2drive().insert_probability, 0.1);
        assert_eq!("b2d".parse::<Preset>().unwrap(), Preset::Bench2Drive);
        assert_eq!(
            "nuScenes".parse::<Preset>().unwrap().config(),
            AugmentConfig::nuscenes()
        );
        assert!(
            "kitti"
                .parse::<Preset>()
                .unwrap_err()
                .to_string()
                .contains("nuscenes")
        );
    }

    #[test]
    fn algorithm_switch_parses_and_validates() {
        assert_eq!(AugmentConfig::default().algorithm, Algorithm::Official);
        assert_eq!(AugmentConfig::paper().algorithm, Algorithm::Paper);
        let cfg = AugmentConfig::from_toml_str("algorithm = \"paper\"").unwrap();
        assert_eq!(cfg.algorithm, Algorithm::Paper);
        let cfg = AugmentConfig::from_toml_str(
            "[official]\nsafety_threshold_m = 4.0\nagent_timing = \"consistent\"",
        )
        .unwrap();
        assert_eq!(cfg.official.safety_threshold_m, 4.0);
        assert_eq!(cfg.official.agent_timing, AgentTiming::Consistent);
        assert_eq!(cfg.official.path_points, 15);
        let err = AugmentConfig::from_toml_str("algorithm = \"fancy\"").unwrap_err();
        assert!(err.to_string().contains("algorithm"), "{err}");
        let err = "fancy".parse::<Algorithm>().unwrap_err().to_string();
        assert!(err.contains("official") && err.contains("paper"), "{err}");
        assert_eq!("Paper".parse::<Algorithm>().unwrap(), Algorithm::Paper);
        // The official algorithm needs 5 Hz; the paper one does not.
        let err = AugmentConfig::from_toml_str("step_s = 0.5\nhorizon_s = 3.0").unwrap_err();
        assert!(err.to_string().contains("step_s"), "{err}");
        AugmentConfig::from_toml_str(
            "algorithm = \"paper\"\nstep_s = 0.5\nhorizon_s = 3.0\nthreat_step_range = [1, 6]",
        )
        .unwrap();
        let err = AugmentConfig::from_toml_str("[official]\npath_points = 2").unwrap_err();
        assert!(err.to_string().contains("official.path_points"), "{err}");
        let err =
            AugmentConfig::from_toml_str("[official]\nsafety_threshold_m = -1.0").unwrap_err();
        assert!(
            err.to_string().contains("official.safety_threshold_m"),
            "{err}"
        );
    }

    #[test]
    fn toml_defaults_and_unknown_keys() {
        let cfg = AugmentConfig::from_toml_str("insert_probability = 0.3\nseed = 7").unwrap();
        assert_eq!(cfg.insert_probability, 0.3);
        assert_eq!(cfg.seed, 7);
        assert_eq!(cfg.safe_distance_m, 3.0);
        let err = AugmentConfig::from_toml_str("safe_distance = 3.0").unwrap_err();
        assert!(err.to_string().contains("safe_distance"), "{err}");
    }

    #[test]
    fn invalid_values_name_the_field() {
        let err = AugmentConfig::from_toml_str("insert_probability = 1.5").unwrap_err();
        assert!(err.to_string().contains("insert_probability"), "{err}");
        let err = AugmentConfig::from_toml_str("horizon_s = 3.1").unwrap_err();
        assert!(err.to_string().contains("horizon_s"), "{err}");
        let err = AugmentConfig::from_toml_str("near_range_m = [9.0, 2.0]").unwrap_err();
        assert!(err.to_string().contains("near_range_m"), "{err}");
        let err = AugmentConfig::from_toml_str("threat_step_range = [3, 20]").unwrap_err();
        assert!(err.to_string().contains("threat_step_range"), "{err}");
    }
}
