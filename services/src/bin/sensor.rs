//! `aligndrive-sensor`: the frame source (synthetic scene or replay).
use clap::Parser;

fn main() -> anyhow::Result<()> {
    aligndrive_services::init_tracing();
    let args = aligndrive_services::StageArgs::parse();
    let cfg = aligndrive_services::load_config(args.config.as_deref())?;
    let mut p = aligndrive_runtime::Process::start(aligndrive_contracts::Stage::Sensor, cfg)?;
    aligndrive_runtime::nodes::run_sensor(&mut p, args.frames)?;
    Ok(())
}
