//! One `aligndrive run` as a measured subprocess: a copy of the configuration on its own
//! service prefix, the end-of-run statistics read back (`--stats-json`). Shared by
//! `bench tracing` and `bench pipeline`.

use std::path::{Path, PathBuf};
use std::process::Command;

use aligndrive_contracts::Stage;
use anyhow::Context as _;

/// What one run measured (ns), from control's end-of-run statistics.
#[derive(Debug, Clone, Copy, Default)]
pub struct RunStats {
    /// Each stage's compute p50 (None where the stage reported no frame).
    pub compute_p50: [Option<u64>; aligndrive_contracts::STAGES],
    /// End-to-end p50.
    pub e2e_p50: u64,
    /// End-to-end p99.
    pub e2e_p99: u64,
    /// Frames in the statistics.
    pub frames: u64,
    /// Spans recorded (with tracing on).
    pub spans: u64,
}

/// Removes the files and folders it names when dropped.
pub struct Cleanup(pub Vec<PathBuf>);

impl Drop for Cleanup {
    fn drop(&mut self) {
        for p in &self.0 {
            if p.is_dir() {
                let _ = std::fs::remove_dir_all(p);
            } else {
                let _ = std::fs::remove_file(p);
            }
        }
    }
}

/// Sets `[table] key = v` in a configuration document.
fn set(doc: &mut toml::Table, table: &str, key: &str, v: toml::Value) {
    let t = doc
        .entry(table.to_owned())
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if let Some(t) = t.as_table_mut() {
        t.insert(key.to_owned(), v);
    }
}

/// What every `aligndrive run` of a bench shares.
pub struct RunSpec {
    /// The launcher binary (resolved once: a rebuild during the bench replaces the file).
    pub exe: PathBuf,
    /// The configuration document each run's copy starts from.
    pub base: toml::Table,
    /// Where that configuration lives (the copies go beside it, so relative paths resolve).
    pub cfg_path: PathBuf,
    /// A scratch folder for the statistics and traces.
    pub work: PathBuf,
    /// The configuration's service prefix (each run extends it with its tag).
    pub prefix: String,
    /// Frames per run.
    pub frames: u64,
}

impl RunSpec {
    /// Reads and validates `config`, makes the scratch folder `aligndrive-bench-{name}-PID`
    /// under the temporary directory and resolves this binary; the returned [`Cleanup`]
    /// removes that folder (and, as runs add them, their files).
    pub fn prepare(config: &Path, frames: u64, name: &str) -> anyhow::Result<(Self, Cleanup)> {
        let cfg = crate::load_config(Some(config))?;
        let text = std::fs::read_to_string(config)
            .with_context(|| format!("reading {}", config.display()))?;
        let base: toml::Table = text.parse()?;
        let work =
            std::env::temp_dir().join(format!("aligndrive-bench-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&work)?;
        let cleanup = Cleanup(vec![work.clone()]);
        let spec = Self {
            exe: std::env::current_exe()?,
            base,
            cfg_path: config.to_path_buf(),
            work,
            prefix: cfg.runtime.service_prefix,
            frames,
        };
        Ok((spec, cleanup))
    }
}

/// Runs `aligndrive run` once on a copy of the configuration with its own service prefix
/// (`tag`, unique per run), span recording `tracing_on`, and returns control's statistics.
/// The copy and the outputs are added to `cleanup`.
pub fn one_run(
    spec: &RunSpec,
    tag: &str,
    tracing_on: bool,
    cleanup: &mut Cleanup,
) -> anyhow::Result<RunStats> {
    let RunSpec {
        exe,
        base,
        cfg_path,
        work,
        prefix,
        frames,
    } = spec;
    let mut doc = base.clone();
    set(
        &mut doc,
        "runtime",
        "service_prefix",
        toml::Value::String(format!("{prefix}-{tag}")),
    );
    // One iceoryx2 prefix for every bench run (iceoryx2 keeps one small file per prefix).
    set(
        &mut doc,
        "runtime",
        "iceoryx2_prefix",
        toml::Value::String("iox2_benchtr_".into()),
    );
    set(
        &mut doc,
        "telemetry",
        "record_spans",
        toml::Value::Boolean(tracing_on),
    );
    let window = doc
        .get("telemetry")
        .and_then(|t| t.get("stats_window"))
        .and_then(toml::Value::as_integer)
        .unwrap_or(512);
    set(
        &mut doc,
        "telemetry",
        "stats_window",
        toml::Value::Integer(window.max(*frames as i64)),
    );
    // Beside the original, so that its relative paths still resolve.
    let dir = cfg_path.parent().unwrap_or(Path::new("."));
    let run_cfg = dir.join(format!(".bench-{tag}.toml"));
    std::fs::write(&run_cfg, doc.to_string())?;
    cleanup.0.push(run_cfg.clone());
    let stats = work.join(format!("{tag}.stats.json"));
    let trace = work.join(format!("{tag}.trace.json"));
    let mut cmd = Command::new(exe);
    cmd.arg("run")
        .arg("--config")
        .arg(&run_cfg)
        .arg("--frames")
        .arg(frames.to_string())
        .arg("--stats-json")
        .arg(&stats);
    if tracing_on {
        cmd.arg("--trace").arg(&trace);
    }
    eprintln!(
        "bench: aligndrive run ({} frames, tracing {})",
        frames,
        if tracing_on { "on" } else { "off" }
    );
    let out = cmd
        .output()
        .with_context(|| format!("starting {}", exe.display()))?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    anyhow::ensure!(
        out.status.success(),
        "aligndrive run failed ({}):\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    // "trace FILE: F frames, S stage slices, L flows, P spans"
    let spans = stdout
        .lines()
        .find(|l| l.starts_with("trace "))
        .and_then(|l| l.rsplit(", ").next())
        .and_then(|s| s.strip_suffix(" spans"))
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or(0);
    let v: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&stats).with_context(|| format!("reading {}", stats.display()))?,
    )?;
    anyhow::ensure!(!v.is_null(), "control published no statistics");
    let ns = |x: &serde_json::Value| x.as_u64().unwrap_or(0);
    let mut r = RunStats {
        e2e_p50: ns(&v["end_to_end"]["p50_ns"]),
        e2e_p99: ns(&v["end_to_end"]["p99_ns"]),
        frames: ns(&v["frames"]),
        spans,
        ..RunStats::default()
    };
    for s in Stage::ALL {
        let c = &v["stages"][s.name()]["compute"];
        r.compute_p50[s.index()] = (ns(&c["count"]) > 0).then(|| ns(&c["p50_ns"]));
    }
    Ok(r)
}

/// The nearest-rank median (the project's one percentile engine).
pub fn median(mut v: Vec<u64>) -> u64 {
    aligndrive_telemetry::nearest_rank(&mut v, 0.5)
}

/// Nanoseconds as milliseconds with three decimals.
pub fn ms(ns: u64) -> String {
    format!("{:.3}", ns as f64 / 1e6)
}
