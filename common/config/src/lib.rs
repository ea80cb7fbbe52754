//! Configuration of AlignDrive-RT: one TOML file (`config/*.toml`) with a section per concern.
//!
//! Parsing is two-stage (ripgrep's habit): serde reads the raw TOML with `deny_unknown_fields`
//! and defaults, then [`Config::validate`] checks every cross-field rule. Both stages report the
//! offending key *and its line*, so a user can fix the file without reading code.
#![deny(missing_docs)]

pub mod control;
pub mod drive_path;
mod error;
pub mod faults;
pub mod input;
mod locate;
pub mod longitudinal;
pub mod model;
pub mod runtime;
pub mod selection;
pub mod telemetry;

use std::path::{Path, PathBuf};

use serde::Deserialize;

pub use control::ControlConfig;
pub use drive_path::DrivePathConfig;
pub use error::ConfigError;
pub use faults::FaultSpec;
pub use input::InputConfig;
pub use longitudinal::{AnchorSegments, LongitudinalConfig, PathProjection};
pub use model::{ModelConfig, Precision, WeightsConfig, Winograd};
pub use runtime::RuntimeConfig;
pub use selection::SelectionConfig;
pub use telemetry::TelemetryConfig;

/// The whole configuration file.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Perception graph and shared model sizes (`[model]`).
    pub model: ModelConfig,
    /// Where the weights come from (`[weights]`).
    #[serde(default)]
    pub weights: WeightsConfig,
    /// The native camera frames and their preprocessing (`[input]`; default: the official
    /// agent's).
    #[serde(default)]
    pub input: InputConfig,
    /// The official drive-path predictor and the plan side of the query fusion (`[drive_path]`).
    #[serde(default)]
    pub drive_path: DrivePathConfig,
    /// The official longitudinal head (`[longitudinal]`).
    #[serde(default)]
    pub longitudinal: LongitudinalConfig,
    /// The official rule-based selection of the longitudinal candidates (`[selection]`).
    #[serde(default)]
    pub selection: SelectionConfig,
    /// The official agent's PID controller, stuck/creep and navigation rules (`[control]`).
    #[serde(default)]
    pub control: ControlConfig,
    /// Processes, topics, deadlines and safe stop (`[runtime]`).
    #[serde(default)]
    pub runtime: RuntimeConfig,
    /// Logging, span recording and statistics (`[telemetry]`).
    #[serde(default)]
    pub telemetry: TelemetryConfig,
    /// Fault plans per process (`[[faults]]`), for fault-injection runs.
    #[serde(default)]
    pub faults: Vec<FaultSpec>,
    /// Directory the file was read from; relative paths inside the file resolve against it.
    #[serde(skip)]
    pub base_dir: PathBuf,
}

/// The paper's configuration, embedded so that a fresh clone runs without any file.
pub const DEFAULT_TOML: &str = include_str!("../../../config/default.toml");
/// AlignDrive-Small (L=4, K=3), embedded.
pub const SMALL_TOML: &str = include_str!("../../../config/small.toml");
/// The test configuration, embedded.
pub const TINY_TOML: &str = include_str!("../../../config/tiny.toml");
/// The vehicle profile (`config/vehicle.toml`: the official model at the camera's rate,
/// real-time scheduling required, manual safe-stop release), embedded for `aligndrive install`.
pub const VEHICLE_TOML: &str = include_str!("../../../config/vehicle.toml");
/// The shipped iceoryx2 configuration (`config/iceoryx2.toml`), embedded: the one every process
/// uses when `runtime.iceoryx2_config` is not set.
pub const ICEORYX2_TOML: &str = include_str!("../../../config/iceoryx2.toml");
/// The vehicle's iceoryx2 configuration (`config/iceoryx2-vehicle.toml`: its root path in the
/// unit's runtime directory), embedded for `aligndrive install`.
pub const ICEORYX2_VEHICLE_TOML: &str = include_str!("../../../config/iceoryx2-vehicle.toml");

impl Config {
    /// Parses and validates a configuration from TOML text; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let mut cfg: Config =
            toml::from_str(text).map_err(|e| ConfigError::parse(origin, text, &e))?;
        cfg.validate()
            .map_err(|problems| ConfigError::invalid(origin, text, problems))?;
        cfg.base_dir = PathBuf::from(".");
        Ok(cfg)
    }

    /// Reads, parses and validates a configuration file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut cfg = Self::from_toml_str(&text, &path.display().to_string())?;
        cfg.base_dir = path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        Ok(cfg)
    }

    /// The embedded paper configuration (`config/default.toml`).
    pub fn embedded_default() -> Self {
        // The embedded file is validated by a unit test, so this cannot fail in a build that
        // passed its tests; still, never panic: fall back to the error's message in the log.
        Self::from_toml_str(DEFAULT_TOML, "config/default.toml (embedded)")
            .unwrap_or_else(|e| panic!("embedded default config is invalid: {e}"))
    }

    /// Loads `path` if given, else the embedded default.
    pub fn load(path: Option<&Path>) -> Result<Self, ConfigError> {
        match path {
            Some(p) => Self::from_file(p),
            None => Ok(Self::embedded_default()),
        }
    }

    /// Checks every cross-field rule; returns all problems as `(section.key, message)`.
    pub fn validate(&self) -> Result<(), Vec<(String, String)>> {
        let mut problems = Vec::new();
        self.model.validate(&mut problems);
        self.weights.validate(&mut problems);
        self.drive_path.validate(&mut problems);
        self.longitudinal.validate(&self.model, &mut problems);
        self.selection.validate(&mut problems);
        self.control.validate(&mut problems);
        self.input.validate(&self.model, &mut problems);
        self.runtime
            .validate(self.longitudinal.horizon_ms(), &mut problems);
        self.runtime.validate_clock(
            &[
                (
                    "model.bank_max_time_interval",
                    f64::from(self.model.bank_max_time_interval),
                ),
                (
                    "drive_path.max_time_interval",
                    f64::from(self.drive_path.max_time_interval),
                ),
            ],
            &mut problems,
        );
        self.telemetry.validate(&mut problems);
        if problems.is_empty() {
            Ok(())
        } else {
            Err(problems)
        }
    }

    /// Resolves a path from the file against the file's directory.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.base_dir.join(p)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_configs_are_valid() {
        for (name, text) in [
            ("default", DEFAULT_TOML),
            ("small", SMALL_TOML),
            ("tiny", TINY_TOML),
            ("vehicle", VEHICLE_TOML),
        ] {
            if let Err(e) = Config::from_toml_str(text, name) {
                panic!("{name}: {e}");
            }
        }
        let d = Config::embedded_default();
        assert_eq!(d.model.decoder_layers, 6);
        assert_eq!((d.model.det_classes, d.model.map_classes), (12, 6));
        assert_eq!((d.model.plan_num_det, d.model.plan_num_map), (50, 25));
        let s = Config::from_toml_str(SMALL_TOML, "small").unwrap();
        assert_eq!(s.model.decoder_layers, 4);
    }

    #[test]
    fn the_clock_is_named_validated_and_lockstep_in_the_main_job() {
        let d = Config::embedded_default();
        assert_eq!(d.runtime.clock, runtime::ClockMode::Lockstep);
        let t = Config::from_toml_str(TINY_TOML, "tiny").unwrap();
        assert_eq!(t.runtime.clock, runtime::ClockMode::Realtime);
        // An unknown clock: the key, the value and the choices.
        let text = TINY_TOML.replacen("clock = \"realtime\"", "clock = \"sim\"", 1);
        let e = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("clock") && e.contains("sim"), "{e}");
        assert!(e.contains("lockstep") && e.contains("realtime"), "{e}");
        // Lockstep at 0.25 Hz: a 4 s camera period beyond the banks' 2 s memory.
        let text = TINY_TOML
            .replacen("clock = \"realtime\"", "clock = \"lockstep\"", 1)
            .replacen("frame_hz = 5.0", "frame_hz = 0.25", 1);
        let e = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("runtime.frame_hz"), "{e}");
        assert!(e.contains("0.25 Hz") && e.contains("4.000 s"), "{e}");
        assert!(e.contains("model.bank_max_time_interval = 2 s"), "{e}");
        assert!(e.contains("drive_path.max_time_interval"), "{e}");
    }

    #[test]
    fn unknown_key_names_key_and_line() {
        let text = TINY_TOML.replacen("[model]\n", "[model]\nembed_dimz = 3\n", 1);
        let e = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("embed_dimz"), "{e}");
        assert!(e.contains("line"), "{e}");
    }

    #[test]
    fn negative_size_is_refused_with_line() {
        let text = TINY_TOML.replacen("cameras = 6", "cameras = -6", 1);
        let e = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("cameras") || e.contains("line 1"), "{e}");
        assert!(e.contains("line"), "{e}");
    }

    #[test]
    fn winograd_defaults_to_f4_and_an_unknown_value_names_key_and_choices() {
        let cfg = Config::from_toml_str(TINY_TOML, "tiny").expect("tiny");
        assert_eq!(cfg.model.winograd, Winograd::F4);
        let text = TINY_TOML.replacen("winograd = \"f4\"", "winograd = \"f2\"", 1);
        let cfg = Config::from_toml_str(&text, "t.toml").expect("f2");
        assert_eq!(cfg.model.winograd, Winograd::F2);
        let text = TINY_TOML.replacen("winograd = \"f4\"", "winograd = \"f6\"", 1);
        let e = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("winograd") && e.contains("f6"), "{e}");
        assert!(e.contains("f4") && e.contains("f2"), "{e}");
    }

    #[test]
    fn precision_defaults_to_fp32_and_an_unknown_value_names_key_and_choices() {
        let cfg = Config::from_toml_str(TINY_TOML, "tiny").expect("tiny");
        assert_eq!(cfg.model.precision, Precision::Fp32);
        let text = TINY_TOML.replacen("precision = \"fp32\"", "precision = \"bf16\"", 1);
        let cfg = Config::from_toml_str(&text, "t.toml").expect("bf16");
        assert_eq!(cfg.model.precision, Precision::Bf16);
        let text = TINY_TOML.replacen("precision = \"fp32\"", "precision = \"fp16\"", 1);
        let e = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("precision") && e.contains("fp16"), "{e}");
        assert!(e.contains("fp32") && e.contains("bf16"), "{e}");
        let line = TINY_TOML
            .lines()
            .position(|l| l.starts_with("precision"))
            .unwrap()
            + 1;
        assert!(e.contains(&format!("line {line}")), "{e}");
    }

    #[test]
    fn invalid_value_names_key_and_line() {
        let text = TINY_TOML.replacen("num_heads = 8", "num_heads = 7", 1);
        let e = Config::from_toml_str(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("model.num_heads"), "{e}");
        let line = TINY_TOML
            .lines()
            .position(|l| l.starts_with("num_heads"))
            .unwrap()
            + 1;
        assert!(e.contains(&format!("line {line}")), "{e}");
    }
}
