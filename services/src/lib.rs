//! Glue shared by the AlignDrive-RT binaries: argument parsing, configuration loading, the
//! tracing subscriber, the model-stage adapters ([`stages`]), the weight source
//! ([`weights`]), run-time scenario injection ([`scenario`]), the launcher's subcommands
//! ([`cmd`], one module each) and the adapter from the model's controller to the runtime's
//! seam.
#![deny(missing_docs)]

pub mod bench;
pub mod cmd;
pub mod replay;
pub mod scenario;
pub mod stages;
pub mod trace;
pub mod weights;

use std::path::PathBuf;

use aligndrive_config::Config;
use aligndrive_runtime::control::{ControlLaw, PidOutput, PlanView};

/// Arguments every stage binary takes.
#[derive(Debug, clap::Parser)]
pub struct StageArgs {
    /// Configuration file (default: the embedded paper configuration).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Frames to emit (sensor only; default: until stopped).
    #[arg(long)]
    pub frames: Option<u64>,
    /// Fault plan (repeatable, at most one per process; this process runs its own).
    #[arg(long = "fault", value_name = "PLAN", long_help = aligndrive_faults::FAULT_HELP)]
    pub fault: Vec<String>,
    /// Ignore every fault plan (flags, `ALIGNDRIVE_FAULT`, `[[faults]]`): the launcher passes
    /// it on restarts, so a fault happens on the first start only.
    #[arg(long)]
    pub no_faults: bool,
    /// Record spans and dump them with the frame log into this directory (set by
    /// `aligndrive run --trace`).
    #[arg(long, value_name = "DIR")]
    pub trace_dir: Option<PathBuf>,
    /// What-if scenario for the planner (longitudinal only), e.g.
    /// `insert@frame=40,role=threat,start=near,speed=6`.
    #[arg(long)]
    pub scenario: Option<String>,
}

impl StageArgs {
    /// Where this process's fault plan comes from.
    pub fn fault_args(&self) -> aligndrive_runtime::faults::FaultArgs {
        aligndrive_runtime::faults::FaultArgs {
            flags: self.fault.clone(),
            no_faults: self.no_faults,
        }
    }

    /// The configuration, with `--trace-dir` applied.
    pub fn load_config(&self) -> anyhow::Result<Config> {
        let mut cfg = load_config(self.config.as_deref())?;
        if let Some(d) = &self.trace_dir {
            cfg.telemetry.record_spans = true;
            cfg.telemetry.trace_dir = Some(d.clone());
        }
        Ok(cfg)
    }
}

/// The exit code an error asks for: an injected `exit` fault's code, else 1.
pub fn exit_code_of(e: &anyhow::Error) -> u8 {
    use aligndrive_ipc::SendError;
    use aligndrive_runtime::ProcessError;
    for cause in e.chain() {
        if let Some(ProcessError::Send(SendError::InjectedExit { code })) =
            cause.downcast_ref::<ProcessError>()
        {
            return *code;
        }
        if let Some(SendError::InjectedExit { code }) = cause.downcast_ref::<SendError>() {
            return *code;
        }
    }
    1
}

/// The `main` of a pipeline binary: parses the arguments, loads the configuration, installs
/// the telemetry subscriber (`[telemetry]`), applies the process table's OS settings
/// ([`aligndrive_runtime::os`]; a required one that fails refuses the start), runs `body`, and finishes the telemetry on every
/// exit path (the span dump); an injected `exit` fault becomes the process's exit code.
pub fn stage_main(
    stage: aligndrive_contracts::Stage,
    body: impl FnOnce(&StageArgs, Config) -> anyhow::Result<()>,
) -> std::process::ExitCode {
    use clap::Parser;
    let args = StageArgs::parse();
    let cfg = match args.load_config() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("aligndrive-{stage}: {e:#}");
            return std::process::ExitCode::FAILURE;
        }
    };
    let mut guard = match aligndrive_telemetry::init_subscriber(&cfg.telemetry, stage.name()) {
        Ok(g) => g,
        Err(e) => {
            eprintln!("aligndrive-{stage}: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    // The process table's OS settings, before any other thread starts (they inherit them).
    let policy = cfg.runtime.process_policies()[stage.index()];
    let r = match aligndrive_runtime::os::apply(stage, &policy) {
        Ok(_) => body(&args, cfg),
        Err(e) => Err(e.into()),
    };
    if let Err(e) = guard.finish() {
        tracing::warn!(error = %e, "span dump failed");
    }
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            let code = exit_code_of(&e);
            if code == 1 {
                tracing::error!("{e:#}");
            }
            std::process::ExitCode::from(code)
        }
    }
}

/// Installs the tracing subscriber (`RUST_LOG`, default `info`) writing to stderr.
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
    // iceoryx2 logs through its own logger; keep it to errors unless IOX2_LOG_LEVEL says more.
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
}

/// Overrides `runtime.service_prefix` for every process started from this environment
/// (`aligndrive faults` gives each matrix cell its own).
pub const SERVICE_PREFIX_ENV: &str = "ALIGNDRIVE_SERVICE_PREFIX";
/// Overrides `runtime.iceoryx2_prefix` likewise.
pub const IOX2_PREFIX_ENV: &str = "ALIGNDRIVE_IOX2_PREFIX";

/// Loads the configuration given on the command line, or the embedded default, then applies
/// the prefix overrides [`SERVICE_PREFIX_ENV`] and [`IOX2_PREFIX_ENV`] (validated like the
/// file's keys). Every binary loads through here, so the launcher's children inherit them.
pub fn load_config(path: Option<&std::path::Path>) -> anyhow::Result<Config> {
    let mut cfg = Config::load(path)?;
    let var = |name: &str| -> anyhow::Result<Option<String>> {
        match std::env::var(name) {
            Ok(v) => Ok(Some(v)),
            Err(std::env::VarError::NotPresent) => Ok(None),
            Err(e) => anyhow::bail!("{name}: {e}"),
        }
    };
    let service = var(SERVICE_PREFIX_ENV)?;
    let iox = var(IOX2_PREFIX_ENV)?;
    if service.is_none() && iox.is_none() {
        return Ok(cfg);
    }
    if let Some(p) = service {
        cfg.runtime.service_prefix = p;
    }
    if let Some(p) = iox {
        cfg.runtime.iceoryx2_prefix = Some(p);
    }
    if let Err(problems) = cfg.validate() {
        let text: Vec<String> = problems.iter().map(|(k, m)| format!("{k}: {m}")).collect();
        anyhow::bail!(
            "{SERVICE_PREFIX_ENV} / {IOX2_PREFIX_ENV}: {}",
            text.join("; ")
        );
    }
    Ok(cfg)
}

/// The official agent's controller (`aligndrive_model::control::Controller`) behind the
/// runtime's [`ControlLaw`] seam.
#[derive(Debug)]
pub struct OfficialController {
    cfg: aligndrive_config::ControlConfig,
    inner: aligndrive_model::control::Controller,
}

impl OfficialController {
    /// From `[control]`; an invalid section is refused (never indexed with).
    pub fn new(cfg: &aligndrive_config::ControlConfig) -> anyhow::Result<Self> {
        Ok(Self {
            cfg: cfg.clone(),
            inner: aligndrive_model::control::Controller::new(cfg)?,
        })
    }
}

impl ControlLaw for OfficialController {
    fn step(&mut self, plan: &PlanView<'_>, speed: f32) -> Result<PidOutput, String> {
        let out = self
            .inner
            .step(&aligndrive_model::control::ControlInputs {
                waypoints: plan.waypoints,
                fastest_waypoints: plan.fastest_waypoints,
                speed,
                command: plan.command,
                light_state: plan.light_state,
            })
            .map_err(|e| e.to_string())?;
        Ok(PidOutput {
            throttle: out.throttle,
            brake: out.brake,
            steer: out.steer,
            desired_speed: out.desired_speed as f32,
        })
    }

    fn reset(&mut self) {
        if let Ok(c) = aligndrive_model::control::Controller::new(&self.cfg) {
            self.inner = c;
        }
    }
}

/// The body of a model-stage binary: starts the process (reporting `starting` while the
/// weights load), builds the stage from the configuration's weight source, validates what it
/// loaded, and runs the generic tensor loop until SIGTERM.
pub fn run_model_stage(stage: aligndrive_contracts::Stage, args: &StageArgs) -> anyhow::Result<()> {
    use aligndrive_contracts::Stage;
    let cfg = args.load_config()?;
    if args.scenario.is_some() && stage != Stage::Longitudinal {
        anyhow::bail!("--scenario is taken by the longitudinal stage only");
    }
    let scenario = args
        .scenario
        .as_deref()
        .map(|s| -> anyhow::Result<_> {
            let plan: aligndrive_augment::ScenarioPlan = s.parse()?;
            Ok(scenario::ScenarioInjector::new(plan, &cfg)?)
        })
        .transpose()?;
    let mut proc = aligndrive_runtime::Process::start_with(stage, cfg.clone(), &args.fault_args())?;
    let t0 = std::time::Instant::now();
    let src = weights::open(&cfg)?;
    let root = src.root();
    macro_rules! serve {
        ($adapter:expr) => {{
            let mut adapter = $adapter;
            let report = weights::finish_stage(&src)?;
            drop(root);
            drop(src);
            tracing::info!(
                %stage,
                weights = %weights::describe(&cfg),
                tensors = report.tensors,
                parameters = report.parameters,
                ms = t0.elapsed().as_millis() as u64,
                "weights loaded"
            );
            aligndrive_runtime::run_tensor_stage(&mut proc, &mut adapter)?;
        }};
    }
    match stage {
        Stage::Perception => serve!(stages::PerceptionStage::new(&cfg, &root)?),
        Stage::DrivePath => serve!(stages::DrivePathStage::new(&cfg, &root)?),
        Stage::Longitudinal => serve!(stages::LongitudinalStage::new(&cfg, &root, scenario)?),
        other => anyhow::bail!("{other} is not a model stage"),
    }
    Ok(())
}
