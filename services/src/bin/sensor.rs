//! `aligndrive-sensor`: the frame source (synthetic scene or replay).
use aligndrive_contracts::Stage;

fn main() -> std::process::ExitCode {
    aligndrive_services::stage_main(Stage::Sensor, |args, cfg| {
        let mut p =
            aligndrive_runtime::Process::start_with(Stage::Sensor, cfg, &args.fault_args())?;
        aligndrive_runtime::nodes::run_sensor(&mut p, args.frames)?;
        Ok(())
    })
}
