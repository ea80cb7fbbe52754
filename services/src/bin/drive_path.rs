//! `aligndrive-drive-path`: the drive-path predictor.

fn main() -> std::process::ExitCode {
    let stage = aligndrive_contracts::Stage::DrivePath;
    aligndrive_services::stage_main(stage, |args, _cfg| {
        aligndrive_services::run_model_stage(stage, args)
    })
}
