//! `aligndrive record`: subscribes to a running pipeline (same configuration, same prefixes)
//! and writes every data topic to MCAP until SIGINT / SIGTERM (`aligndrive_record`).

use std::io::Write;
use std::path::PathBuf;

use aligndrive_record::{LimitAction, RecordOptions};

/// Arguments of `record` (also taken by `run --record`).
#[derive(Debug, Clone, clap::Args)]
pub struct RecordArgs {
    /// Also record the perception features topic (large: the FPN maps of six cameras).
    #[arg(long)]
    pub record_features: bool,
    /// Most bytes per file; then `--on-limit` decides.
    #[arg(long, value_name = "BYTES")]
    pub max_bytes: Option<u64>,
    /// At the size limit: `rotate` to `NAME.1.mcap`, `NAME.2.mcap`, ... or `stop` recording.
    #[arg(long, value_enum, default_value_t = OnLimit::Rotate)]
    pub on_limit: OnLimit,
    /// Most bytes of samples waiting for the disk; beyond, samples are dropped and counted.
    #[arg(long, value_name = "BYTES", default_value_t = 256 << 20)]
    pub queue_bytes: usize,
    /// Write at most this many bytes per second (simulates a slow disk; for tests and
    /// capacity planning).
    #[arg(long, value_name = "BYTES_PER_S")]
    pub write_rate: Option<u64>,
}

/// `--on-limit`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OnLimit {
    /// Go on in the next file.
    Rotate,
    /// Stop recording (later samples are dropped and counted).
    Stop,
}

/// Arguments of the stand-alone recorder.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Configuration file of the running pipeline (default: the embedded configuration).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The MCAP file to write.
    #[arg(long, short)]
    pub output: PathBuf,
    /// What and how to record.
    #[command(flatten)]
    pub record: RecordArgs,
}

/// The first line `record` prints once it is subscribed (`run --record` waits for it).
pub const READY_LINE: &str = "recording: subscribed";

impl RecordArgs {
    /// The flags as `aligndrive record` takes them (for `run --record`'s child).
    pub fn to_flags(&self) -> Vec<String> {
        let mut v = Vec::new();
        if self.record_features {
            v.push("--record-features".into());
        }
        if let Some(m) = self.max_bytes {
            v.extend(["--max-bytes".into(), m.to_string()]);
        }
        v.extend([
            "--on-limit".into(),
            match self.on_limit {
                OnLimit::Rotate => "rotate".into(),
                OnLimit::Stop => "stop".into(),
            },
            "--queue-bytes".into(),
            self.queue_bytes.to_string(),
        ]);
        if let Some(r) = self.write_rate {
            v.extend(["--write-rate".into(), r.to_string()]);
        }
        v
    }
}

/// Records until stopped, then prints the counters.
pub fn exec(args: Args) -> anyhow::Result<()> {
    let cfg = crate::load_config(args.config.as_deref())?;
    let config_toml = match &args.config {
        Some(p) => std::fs::read_to_string(p)
            .map_err(|e| anyhow::anyhow!("--config {}: {e}", p.display()))?,
        None => aligndrive_config::DEFAULT_TOML.to_string(),
    };
    let opts = RecordOptions {
        output: args.output.clone(),
        features: args.record.record_features,
        max_bytes: args.record.max_bytes,
        on_limit: match args.record.on_limit {
            OnLimit::Rotate => LimitAction::Rotate,
            OnLimit::Stop => LimitAction::Stop,
        },
        queue_bytes: args.record.queue_bytes,
        write_rate: args.record.write_rate,
        config_toml,
        config_path: args.config.as_ref().map(std::path::absolute).transpose()?,
    };
    let stop = aligndrive_record::recorder::stop_flag()?;
    let iox = aligndrive_runtime::process::startup_checks(&cfg)?;
    let summary = aligndrive_record::record(&cfg, &iox, &opts, &stop, || {
        println!("{READY_LINE} ({})", opts.output.display());
        let _ = std::io::stdout().flush();
    })?;
    print!("{summary}");
    Ok(())
}
