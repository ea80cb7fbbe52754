//! `aligndrive-control`: safe stop and the model's PID, the last line before the vehicle.
use clap::Parser;

fn main() -> anyhow::Result<()> {
    aligndrive_services::init_tracing();
    let args = aligndrive_services::StageArgs::parse();
    let cfg = aligndrive_services::load_config(args.config.as_deref())?;
    let mut pid = aligndrive_services::ModelPid(
        aligndrive_model::planning::control::PidController::new(&cfg.planning.pid),
    );
    let mut p = aligndrive_runtime::Process::start(aligndrive_contracts::Stage::Control, cfg)?;
    aligndrive_runtime::nodes::run_control(&mut p, &mut pid)?;
    Ok(())
}
