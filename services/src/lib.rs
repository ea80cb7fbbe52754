//! Glue shared by the AlignDrive-RT binaries: argument parsing, configuration loading, the
//! tracing subscriber, and the adapter from the model's controller to the runtime's seam.
#![deny(missing_docs)]

pub mod bench;

use std::path::PathBuf;

use aligndrive_config::Config;
use aligndrive_runtime::control::{PathFollower, PidOutput};

/// Arguments every stage binary takes.
#[derive(Debug, clap::Parser)]
pub struct StageArgs {
    /// Configuration file (default: the embedded paper configuration).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Frames to emit (sensor only; default: until stopped).
    #[arg(long)]
    pub frames: Option<u64>,
}

/// Installs the tracing subscriber (`RUST_LOG`, default `info`) writing to stderr.
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
    // iceoryx2 logs through its own logger; keep it to errors unless IOX2_LOG_LEVEL says more.
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
}

/// Loads the configuration given on the command line, or the embedded default.
pub fn load_config(path: Option<&std::path::Path>) -> anyhow::Result<Config> {
    Ok(Config::load(path)?)
}

/// The model's PID behind the runtime's [`PathFollower`] seam.
#[derive(Debug)]
pub struct ModelPid(pub aligndrive_model::planning::control::PidController);

impl PathFollower for ModelPid {
    fn step(&mut self, profile: &[f32], path: &[f32], speed: f32) -> PidOutput {
        let c = self.0.step(profile, path, speed);
        PidOutput {
            throttle: c.throttle,
            brake: c.brake,
            steer: c.steer,
            desired_speed: c.desired_speed,
        }
    }

    fn reset(&mut self) {
        self.0.reset();
    }
}
