//! The process side of fault injection: which plan this process runs (from `--fault`,
//! `ALIGNDRIVE_FAULT` and the configuration's `[[faults]]`), and the hooks installed on its
//! node so that its output publisher applies the plan (see `aligndrive_ipc::faults`).

use aligndrive_config::Config;
use aligndrive_contracts::Stage;
use aligndrive_faults::{FaultInjector, FaultPlan, FaultSources, InjectorError, PlanError};

/// Why the process's fault plan could not be set up.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FaultSetupError {
    /// A plan of some source is malformed (the message quotes the grammar).
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// This build has no fault injection, yet a plan was given.
    #[error(transparent)]
    Injector(#[from] InjectorError),
}

/// Where this process's plan comes from.
#[derive(Debug, Clone, Default)]
pub struct FaultArgs {
    /// `--fault PLAN` values (any process; each process picks its own).
    pub flags: Vec<String>,
    /// `--no-faults`: ignore every source (the launcher passes it on restarts, so a restarted
    /// process does not repeat its fault; the environment and the file would otherwise).
    pub no_faults: bool,
}

/// The plan `stage` runs: every source is validated whole (a bad plan for any process is
/// refused), the strongest source wins (flags, then the environment, then the file).
pub fn plan_for(
    stage: Stage,
    cfg: &Config,
    args: &FaultArgs,
) -> Result<Option<FaultPlan>, FaultSetupError> {
    if args.no_faults {
        return Ok(None);
    }
    let env = aligndrive_faults::env_value()?;
    let sources = FaultSources::load(&cfg.faults, env.as_deref(), &args.flags)?;
    Ok(sources.plan_for(stage).cloned())
}

/// The injector of `stage` (one that never interferes without a plan). A production build
/// (feature `fault-injection` off) refuses any plan instead of ignoring it.
pub fn injector_for(
    stage: Stage,
    cfg: &Config,
    args: &FaultArgs,
) -> Result<FaultInjector, FaultSetupError> {
    let plan = plan_for(stage, cfg, args)?;
    if let Some(p) = &plan {
        tracing::warn!(plan = %p, "fault injection armed");
    }
    Ok(FaultInjector::new(plan)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Config {
        Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap()
    }

    #[test]
    fn flags_pick_the_process_and_no_faults_wins() {
        let cfg = tiny();
        let args = FaultArgs {
            flags: vec!["longitudinal=crash@frame=40".into()],
            no_faults: false,
        };
        let p = plan_for(Stage::Longitudinal, &cfg, &args).unwrap();
        assert_eq!(p.unwrap().to_string(), "longitudinal=crash@frame=40");
        assert!(plan_for(Stage::Control, &cfg, &args).unwrap().is_none());
        let off = FaultArgs {
            no_faults: true,
            ..args
        };
        assert!(plan_for(Stage::Longitudinal, &cfg, &off).unwrap().is_none());
    }

    #[test]
    fn a_bad_plan_for_any_process_is_refused_with_the_grammar() {
        let args = FaultArgs {
            flags: vec!["perception=melt@frame=1".into()],
            no_faults: false,
        };
        let e = plan_for(Stage::Control, &tiny(), &args).unwrap_err();
        assert!(e.to_string().contains("clock_skew"), "{e}");
    }
}
