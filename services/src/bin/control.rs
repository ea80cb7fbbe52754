//! `aligndrive-control`: safe stop and the model's PID, the last line before the vehicle.
use aligndrive_contracts::Stage;

fn main() -> std::process::ExitCode {
    aligndrive_services::stage_main(Stage::Control, |args, cfg| {
        let mut pid = aligndrive_services::ModelPid(
            aligndrive_model::planning::control::PidController::new(&cfg.planning.pid),
        );
        let mut p =
            aligndrive_runtime::Process::start_with(Stage::Control, cfg, &args.fault_args())?;
        aligndrive_runtime::nodes::run_control(&mut p, &mut pid)?;
        Ok(())
    })
}
