//! `aligndrive`: the launcher. Each subcommand lives in `aligndrive_services::cmd::*`.
use clap::{Parser, Subcommand};

use aligndrive_services::cmd;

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
    Run(cmd::run::Args),
    /// Generate the whole graph's weights from the config's seed into a safetensors file.
    GenWeights(cmd::gen_weights::Args),
    /// Validate the config's weights against every stage of the graph.
    CheckWeights(cmd::check_weights::Args),
    /// Convert a PyTorch checkpoint (.pth) to safetensors, validated against the config's graph.
    Convert(cmd::convert::Args),
    /// Planning-oriented augmentation of a dataset file.
    Augment(cmd::augment::Args),
    /// Benchmarks.
    Bench(cmd::bench::Args),
    /// Live view of a running pipeline: processes, inputs, per-stage latency (q quits).
    Top(cmd::top::Args),
    /// Run the fault matrix (every process × every fault kind) in closed loop and judge it.
    Faults(cmd::faults::Args),
    /// Install the binaries, configurations, systemd unit and user on a target (deploy/).
    Install(cmd::install::Args),
    /// Record every data topic of a running pipeline to MCAP (until SIGINT / SIGTERM).
    Record(cmd::record::Args),
    /// Re-run one stage on a recording and compare its outputs with the recorded ones.
    Replay(cmd::replay::Args),
    /// Draw the bird's-eye picture of one recorded frame (SVG, or PNG with --png).
    View(cmd::view::Args),
    /// Every data topic's contract (service, iceoryx2 types, header, tensor layout); --json
    /// for the document the Python client reads.
    Contracts(cmd::contracts::Args),
}

fn main() -> std::process::ExitCode {
    aligndrive_services::init_tracing();
    let r = match Cli::parse().cmd {
        Cmd::Run(a) => cmd::run::exec(a),
        Cmd::GenWeights(a) => cmd::gen_weights::exec(a),
        Cmd::CheckWeights(a) => cmd::check_weights::exec(a),
        Cmd::Convert(a) => cmd::convert::exec(a),
        Cmd::Augment(a) => cmd::augment::exec(a),
        Cmd::Bench(a) => cmd::bench::exec(a),
        Cmd::Top(a) => cmd::top::exec(a),
        Cmd::Faults(a) => cmd::faults::exec(a),
        Cmd::Install(a) => cmd::install::exec(a),
        Cmd::Record(a) => cmd::record::exec(a),
        Cmd::Replay(a) => cmd::replay::exec(a),
        Cmd::View(a) => cmd::view::exec(a),
        Cmd::Contracts(a) => cmd::contracts::exec(a),
    };
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("aligndrive: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
