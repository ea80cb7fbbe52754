//! `aligndrive-longitudinal`: the longitudinal stage.
//!
//! The compute comes from `aligndrive-model`; the adapter (a `aligndrive_runtime::Stage`
//! carving the loaned sample per the contracts' layout) is wired once the model's forward API
//! is final. Until then this binary refuses to start instead of publishing anything fake.
use clap::Parser;

fn main() -> anyhow::Result<()> {
    aligndrive_services::init_tracing();
    let args = aligndrive_services::StageArgs::parse();
    let _cfg = aligndrive_services::load_config(args.config.as_deref())?;
    anyhow::bail!(
        "the longitudinal stage adapter is not wired to aligndrive-model yet; disable it with \
         [runtime.processes.longitudinal] enabled = false"
    )
}
