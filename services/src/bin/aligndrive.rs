//! `aligndrive`: the launcher (`run`), the transport bench (`bench transport`); `gen-weights`
//! is reserved for the model's weight generator.
use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "aligndrive",
    about = "AlignDrive-RT: multi-process end-to-end driving runtime"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Start every process of the table, run, print the per-stage latency summary.
    Run {
        /// Configuration file (default: the embedded paper configuration).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Frames the sensor emits (default: until SIGINT / SIGTERM).
        #[arg(long)]
        frames: Option<u64>,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: Bench,
    },
}

#[derive(Debug, Subcommand)]
enum Bench {
    /// Feature-tensor latency through iceoryx2 (event wake-up) vs one memcpy.
    Transport {
        /// Configuration file (default: the embedded paper configuration).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Samples.
        #[arg(long, default_value_t = 200)]
        iters: u64,
    },
    /// The subscriber side of `transport` (started by it).
    #[command(hide = true)]
    TransportSub {
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        iters: u64,
        #[arg(long)]
        tag: String,
    },
}

fn main() -> std::process::ExitCode {
    aligndrive_services::init_tracing();
    match real_main() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("aligndrive: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn real_main() -> anyhow::Result<()> {
    match Cli::parse().cmd {
        Cmd::Run { config, frames } => {
            let cfg = aligndrive_services::load_config(config.as_deref())?;
            let config_path = config.map(std::path::absolute).transpose()?;
            let opts = aligndrive_runtime::launch::LaunchOptions {
                config_path,
                frames,
                bin_dir: aligndrive_runtime::launch::bin_dir(),
            };
            let summary = aligndrive_runtime::launch::run(&cfg, &opts)?;
            println!("{summary}");
        }
        Cmd::Bench {
            what: Bench::Transport { config, iters },
        } => {
            let cfg = aligndrive_services::load_config(config.as_deref())?;
            let abs = config.map(std::path::absolute).transpose()?;
            println!(
                "{}",
                aligndrive_services::bench::run_transport(&cfg, abs.as_deref(), iters)?
            );
        }
        Cmd::Bench {
            what: Bench::TransportSub { config, iters, tag },
        } => {
            let mut cfg = aligndrive_services::load_config(config.as_deref())?;
            aligndrive_services::bench::isolate(&mut cfg, &tag);
            aligndrive_services::bench::run_subscriber(&cfg, iters)?;
        }
    }
    Ok(())
}
