//! `aligndrive-control`: safe stop and the official agent's controller, the last line before
//! the vehicle.
use aligndrive_contracts::Stage;

/// Counts heap allocations for the health report (`heap_allocations`: flat while frames flow).
#[global_allocator]
static HEAP: aligndrive_telemetry::heap::Counting = aligndrive_telemetry::heap::Counting;

fn main() -> std::process::ExitCode {
    aligndrive_services::stage_main(Stage::Control, |args, cfg| {
        let mut law = aligndrive_services::OfficialController::new(&cfg.control)?;
        let mut p =
            aligndrive_runtime::Process::start_with(Stage::Control, cfg, &args.fault_args())?;
        aligndrive_runtime::nodes::run_control(&mut p, &mut law)?;
        Ok(())
    })
}
