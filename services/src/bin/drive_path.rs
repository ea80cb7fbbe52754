//! `aligndrive-drive-path`: the drive-path predictor.

/// Counts heap allocations for the health report (`heap_allocations`: flat while frames flow).
#[global_allocator]
static HEAP: aligndrive_telemetry::heap::Counting = aligndrive_telemetry::heap::Counting;

fn main() -> std::process::ExitCode {
    let stage = aligndrive_contracts::Stage::DrivePath;
    aligndrive_services::stage_main(stage, |args, _cfg| {
        aligndrive_services::run_model_stage(stage, args)
    })
}
