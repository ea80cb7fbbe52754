//! `aligndrive-longitudinal`: agent re-encode, the longitudinal module and collision-aware selection.

fn main() -> std::process::ExitCode {
    let stage = aligndrive_contracts::Stage::Longitudinal;
    aligndrive_services::stage_main(stage, |args, _cfg| {
        aligndrive_services::run_model_stage(stage, args)
    })
}
