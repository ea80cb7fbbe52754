//! `aligndrive-perception`: the perception stage (backbone, FPN, agent and map decoders).

fn main() -> std::process::ExitCode {
    let stage = aligndrive_contracts::Stage::Perception;
    aligndrive_services::stage_main(stage, |args, _cfg| {
        aligndrive_services::run_model_stage(stage, args)
    })
}
