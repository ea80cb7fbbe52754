//! `aligndrive bench`: the transport, stage, pipeline and tracing benches (logic in
//! [`crate::bench`], [`super::bench_pipeline`], [`super::bench_tracing`]).

use std::path::PathBuf;

use anyhow::Context as _;

/// Arguments of `bench`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    what: What,
}

#[derive(Debug, clap::Subcommand)]
enum What {
    /// The feature tensor through iceoryx2 (event wake-up, two processes): the hand-off of a
    /// loaned sample, and a consumer that reads every byte (latency, GB/s).
    Transport {
        /// Configuration file (default: the embedded paper configuration).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Samples.
        #[arg(long, default_value_t = 200)]
        iters: u64,
    },
    /// The three model stages in one process (no IPC): per-stage latency on this machine.
    Stages {
        /// Configuration file (default: the embedded paper configuration).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Frames (after one warm-up frame).
        #[arg(long, default_value_t = 5)]
        iters: u64,
        /// Also write the per-stage compute p50 (ns) as JSON to this file
        /// (`{"perception": {"p50_ns": ..}, ..}`; `bench pipeline` reads it).
        #[arg(long)]
        stats_json: Option<PathBuf>,
    },
    /// The pipeline against the stages alone (issue 13 point 6): `aligndrive run`s, each
    /// between two `bench stages`, each stage's compute p50 in both and their ratio (logic in
    /// [`super::bench_pipeline`]).
    Pipeline(super::bench_pipeline::Args),
    /// The whole pipeline with span recording off and on: per-stage compute p50, end-to-end
    /// p50/p99 and the per-frame overhead (logic in [`super::bench_tracing`]).
    Tracing(super::bench_tracing::Args),
    /// The subscriber side of `transport` (started by it).
    #[command(hide = true)]
    TransportSub {
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        iters: u64,
        #[arg(long)]
        tag: String,
        #[arg(long, value_enum)]
        consumer: crate::bench::Consumer,
    },
}

/// Runs the chosen bench.
pub fn exec(args: Args) -> anyhow::Result<()> {
    match args.what {
        What::Transport { config, iters } => {
            let cfg = crate::load_config(config.as_deref())?;
            let abs = config.map(std::path::absolute).transpose()?;
            println!(
                "{}",
                crate::bench::run_transport(&cfg, abs.as_deref(), iters)?
            );
        }
        What::Stages {
            config,
            iters,
            stats_json,
        } => {
            anyhow::ensure!(iters > 0, "--iters must be at least 1");
            let cfg = crate::load_config(config.as_deref())?;
            let bench = crate::bench::run_stages(&cfg, iters)?;
            println!("{}", bench.table);
            if let Some(path) = stats_json {
                let json: serde_json::Map<String, serde_json::Value> = crate::bench::MODEL_STAGES
                    .iter()
                    .zip(bench.p50_ns)
                    .map(|(s, ns)| (s.name().to_owned(), serde_json::json!({ "p50_ns": ns })))
                    .collect();
                std::fs::write(&path, serde_json::Value::Object(json).to_string())
                    .with_context(|| format!("writing {}", path.display()))?;
            }
        }
        What::Pipeline(a) => println!("{}", super::bench_pipeline::run(&a)?),
        What::Tracing(a) => println!("{}", super::bench_tracing::run(&a)?),
        What::TransportSub {
            config,
            iters,
            tag,
            consumer,
        } => {
            let mut cfg = crate::load_config(config.as_deref())?;
            crate::bench::isolate(&mut cfg, &tag);
            crate::bench::run_subscriber(&cfg, iters, consumer)?;
        }
    }
    Ok(())
}
