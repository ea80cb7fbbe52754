//! `aligndrive-sensor`: the frame source (synthetic scene or replay).
use aligndrive_contracts::Stage;

/// Counts heap allocations for the health report (`heap_allocations`: flat while frames flow).
#[global_allocator]
static HEAP: aligndrive_telemetry::heap::Counting = aligndrive_telemetry::heap::Counting;

fn main() -> std::process::ExitCode {
    aligndrive_services::stage_main(Stage::Sensor, |args, cfg| {
        let mut p =
            aligndrive_runtime::Process::start_with(Stage::Sensor, cfg, &args.fault_args())?;
        aligndrive_runtime::nodes::run_sensor(&mut p, args.frames)?;
        Ok(())
    })
}
