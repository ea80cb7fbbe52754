//! `aligndrive-vehicle`: the kinematic bicycle closing the loop.
use aligndrive_contracts::Stage;

fn main() -> std::process::ExitCode {
    aligndrive_services::stage_main(Stage::Vehicle, |args, cfg| {
        let mut p =
            aligndrive_runtime::Process::start_with(Stage::Vehicle, cfg, &args.fault_args())?;
        aligndrive_runtime::nodes::run_vehicle(&mut p)?;
        Ok(())
    })
}
