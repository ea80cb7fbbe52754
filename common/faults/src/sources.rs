//! Where plans come from: the configuration's `[[faults]]` entries, the `ALIGNDRIVE_FAULT`
//! environment variable (for service units) and `--fault` flags; strongest last.
//!
//! ```toml
//! [[faults]]
//! process = "longitudinal"
//! plan = "crash@frame=40"
//! ```
//!
//! Each source is validated whole (a malformed plan for any process is refused, not only the
//! reader's own), and holds at most one plan per process. Across sources the strongest wins:
//! `--fault` over `ALIGNDRIVE_FAULT` over `[[faults]]`.

use aligndrive_contracts::Stage;
use serde::Deserialize;

use crate::grammar::PlanError;
use crate::plan::FaultPlan;

/// Name of the environment variable; its value holds plans separated by `;`.
pub const ENV_VAR: &str = "ALIGNDRIVE_FAULT";

pub use aligndrive_config::FaultSpec;

/// The validated plan of one `[[faults]]` entry.
pub fn spec_to_plan(spec: &FaultSpec) -> Result<FaultPlan, PlanError> {
    FaultPlan::parse_label(&spec.process, &spec.plan)
}

/// The `[[faults]]` entry that reproduces `plan`.
pub fn plan_to_spec(p: &FaultPlan) -> FaultSpec {
    FaultSpec {
        process: p.process.name().to_string(),
        plan: p.label(),
    }
}

/// Only the `[[faults]]` array of a configuration file; every other key is ignored (the
/// configuration crate validates those).
#[derive(Debug, Clone, Default, PartialEq, Eq, Deserialize)]
pub struct FaultSection {
    /// The entries.
    #[serde(default)]
    pub faults: Vec<FaultSpec>,
}

impl FaultSection {
    /// Reads the `[[faults]]` entries out of a whole configuration file.
    pub fn from_toml_str(text: &str) -> Result<Self, PlanError> {
        toml::from_str(text).map_err(|e| PlanError::Section {
            detail: e.to_string(),
        })
    }
}

/// The plans of every source, each validated and with at most one plan per process.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FaultSources {
    /// From `[[faults]]`.
    pub config: Vec<FaultPlan>,
    /// From `ALIGNDRIVE_FAULT`.
    pub env: Vec<FaultPlan>,
    /// From `--fault`.
    pub flags: Vec<FaultPlan>,
}

fn unique(plans: Vec<FaultPlan>, source_name: &'static str) -> Result<Vec<FaultPlan>, PlanError> {
    for (i, p) in plans.iter().enumerate() {
        if let Some(q) = plans[..i].iter().find(|q| q.process == p.process) {
            return Err(PlanError::DuplicateProcess {
                process: p.process,
                source_name,
                first: q.to_string(),
                second: p.to_string(),
            });
        }
    }
    Ok(plans)
}

/// Parses `--fault` values.
pub fn parse_flags<S: AsRef<str>>(flags: &[S]) -> Result<Vec<FaultPlan>, PlanError> {
    let plans = flags
        .iter()
        .map(|f| FaultPlan::parse(f.as_ref()))
        .collect::<Result<Vec<_>, _>>()?;
    unique(plans, "--fault")
}

/// Parses a value of `ALIGNDRIVE_FAULT`: plans separated by `;` (empty entries ignored).
pub fn parse_env(value: &str) -> Result<Vec<FaultPlan>, PlanError> {
    let plans = value
        .split(';')
        .filter(|s| !s.trim().is_empty())
        .map(FaultPlan::parse)
        .collect::<Result<Vec<_>, _>>()?;
    unique(plans, ENV_VAR)
}

/// Parses `[[faults]]` entries.
pub fn parse_specs(specs: &[FaultSpec]) -> Result<Vec<FaultPlan>, PlanError> {
    let plans = specs
        .iter()
        .map(spec_to_plan)
        .collect::<Result<Vec<_>, _>>()?;
    unique(plans, "[[faults]]")
}

/// The value of `ALIGNDRIVE_FAULT` in this process's environment (`None`: unset).
pub fn env_value() -> Result<Option<String>, PlanError> {
    match std::env::var_os(ENV_VAR) {
        None => Ok(None),
        Some(v) => v
            .into_string()
            .map(Some)
            .map_err(|_| PlanError::EnvNotUnicode),
    }
}

impl FaultSources {
    /// Validates every source. `env` is the value of [`ENV_VAR`] (see [`env_value`]).
    pub fn load<S: AsRef<str>>(
        specs: &[FaultSpec],
        env: Option<&str>,
        flags: &[S],
    ) -> Result<Self, PlanError> {
        Ok(Self {
            config: parse_specs(specs)?,
            env: env.map(parse_env).transpose()?.unwrap_or_default(),
            flags: parse_flags(flags)?,
        })
    }

    /// The plan of `process`: its `--fault`, else its `ALIGNDRIVE_FAULT` entry, else its
    /// `[[faults]]` entry.
    pub fn plan_for(&self, process: Stage) -> Option<&FaultPlan> {
        [&self.flags, &self.env, &self.config]
            .into_iter()
            .find_map(|src| src.iter().find(|p| p.process == process))
    }

    /// The winning plan of every process, in pipeline order (what the launcher forwards).
    pub fn resolved(&self) -> Vec<FaultPlan> {
        Stage::ALL
            .into_iter()
            .filter_map(|s| self.plan_for(s).cloned())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::FaultKind;

    #[test]
    fn toml_section_reads_entries_and_ignores_the_rest() {
        let text = r#"
            [model]
            cameras = 6
            [[faults]]
            process = "longitudinal"
            plan = "crash@frame=40"
            [[faults]]
            process = "perception"
            plan = "delay@ms=300,p=0.5"
        "#;
        let s = FaultSection::from_toml_str(text).unwrap();
        assert_eq!(s.faults.len(), 2);
        let plans = parse_specs(&s.faults).unwrap();
        assert_eq!(plans[0].to_string(), "longitudinal=crash@frame=40");
        assert_eq!(plan_to_spec(&plans[1]), s.faults[1]);
        assert_eq!(FaultSection::from_toml_str("").unwrap().faults, vec![]);
        let e = FaultSection::from_toml_str(
            "[[faults]]\nprocess = \"x\"\nplan = \"crash\"\nwhen = 3\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("when"), "{e}");
        let e = parse_specs(&[FaultSpec {
            process: "control".into(),
            plan: "crash".into(),
        }])
        .unwrap_err();
        assert!(e.to_string().contains("`crash` needs `frame`"), "{e}");
    }

    #[test]
    fn precedence_flag_over_env_over_config() {
        let specs = [
            FaultSpec {
                process: "perception".into(),
                plan: "drop@p=0.1".into(),
            },
            FaultSpec {
                process: "control".into(),
                plan: "hang@frame=3".into(),
            },
        ];
        let s = FaultSources::load(
            &specs,
            Some(" perception=drop@p=0.2 ; sensor=clock_skew@ms=-500;"),
            &["perception=drop@p=0.3"],
        )
        .unwrap();
        assert_eq!(s.plan_for(Stage::Perception).unwrap().params.p, Some(0.3));
        assert_eq!(
            s.plan_for(Stage::Sensor).unwrap().kind,
            FaultKind::ClockSkew
        );
        assert_eq!(s.plan_for(Stage::Control).unwrap().kind, FaultKind::Hang);
        assert_eq!(s.plan_for(Stage::Vehicle), None);
        let names: Vec<_> = s.resolved().iter().map(|p| p.process).collect();
        assert_eq!(names, [Stage::Sensor, Stage::Perception, Stage::Control]);
    }

    #[test]
    fn one_plan_per_process_per_source() {
        let e = parse_flags(&["control=hang@frame=1", "control=crash@frame=2"]).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("two fault plans for `control` in --fault"),
            "{msg}"
        );
        assert!(parse_env("control=hang@frame=1;control=crash@frame=2").is_err());
        // A bad plan for another process is still refused.
        assert!(FaultSources::load::<&str>(&[], Some("vehicle=wobble"), &[]).is_err());
    }
}
