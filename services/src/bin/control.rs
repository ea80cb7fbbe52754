//! `aligndrive-control`: safe stop and the official agent's controller, the last line before
//! the vehicle.
use aligndrive_contracts::Stage;

fn main() -> std::process::ExitCode {
    aligndrive_services::stage_main(Stage::Control, |args, cfg| {
        let mut law = aligndrive_services::OfficialController::new(&cfg.control)?;
        let mut p =
            aligndrive_runtime::Process::start_with(Stage::Control, cfg, &args.fault_args())?;
        aligndrive_runtime::nodes::run_control(&mut p, &mut law)?;
        Ok(())
    })
}
