//! `aligndrive bench`: the transport bench (logic in [`crate::bench`]).

use std::path::PathBuf;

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
    },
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
        What::Stages { config, iters } => {
            let cfg = crate::load_config(config.as_deref())?;
            println!("{}", crate::bench::run_stages(&cfg, iters)?);
        }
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
