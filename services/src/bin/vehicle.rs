//! `aligndrive-vehicle`: the kinematic bicycle closing the loop.
use aligndrive_contracts::Stage;

/// Counts heap allocations for the health report (`heap_allocations`: flat while frames flow).
#[global_allocator]
static HEAP: aligndrive_telemetry::heap::Counting = aligndrive_telemetry::heap::Counting;

fn main() -> std::process::ExitCode {
    aligndrive_services::stage_main(Stage::Vehicle, |args, cfg| {
        let mut p =
            aligndrive_runtime::Process::start_with(Stage::Vehicle, cfg, &args.fault_args())?;
        aligndrive_runtime::nodes::run_vehicle(&mut p)?;
        Ok(())
    })
}
