//! `aligndrive bench tracing`: what span recording costs the pipeline. Runs the whole
//! multi-process pipeline (`aligndrive run`) with tracing off and on (`--trace`: every
//! process records its spans and frame stamps) in the same invocation, alternating the order
//! per round, each run on its own service prefix, and compares control's end-of-run
//! statistics (`--stats-json`): per-stage compute p50 and end-to-end p50/p99, and the
//! per-frame overhead.

use std::path::{Path, PathBuf};
use std::process::Command;

use aligndrive_contracts::Stage;
use anyhow::Context as _;

/// Arguments of `bench tracing`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Configuration file (its copies for the runs are written beside it, then removed).
    #[arg(long, default_value = "config/tiny.toml")]
    pub config: PathBuf,
    /// Frames per run.
    #[arg(long, default_value_t = 60)]
    pub frames: u64,
    /// Rounds (each one run off and one on; the table shows the median over rounds).
    #[arg(long, default_value_t = 1)]
    pub rounds: u32,
}

/// What one run measured (ns).
#[derive(Debug, Clone, Copy, Default)]
struct RunStats {
    compute_p50: [Option<u64>; aligndrive_contracts::STAGES],
    e2e_p50: u64,
    e2e_p99: u64,
    frames: u64,
    spans: u64,
}

/// Removes the files it names when dropped.
struct Cleanup(Vec<PathBuf>);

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

fn set(doc: &mut toml::Table, table: &str, key: &str, v: toml::Value) {
    let t = doc
        .entry(table.to_owned())
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if let Some(t) = t.as_table_mut() {
        t.insert(key.to_owned(), v);
    }
}

/// One `aligndrive run` of the bench.
struct RunSpec<'a> {
    /// The launcher binary (resolved once: a rebuild during the bench replaces the file).
    exe: &'a Path,
    base: &'a toml::Table,
    cfg_path: &'a Path,
    work: &'a Path,
    prefix: &'a str,
    frames: u64,
}

fn one_run(
    spec: &RunSpec,
    round: u32,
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
    } = *spec;
    let tag = format!(
        "bt{}-{}{round}",
        std::process::id(),
        if tracing_on { "on" } else { "off" }
    );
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
        toml::Value::Integer(window.max(frames as i64)),
    );
    // Beside the original, so that its relative paths still resolve.
    let dir = cfg_path.parent().unwrap_or(Path::new("."));
    let run_cfg = dir.join(format!(".bench-tracing-{tag}.toml"));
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
        "bench tracing: run with tracing {}",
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
fn median(mut v: Vec<u64>) -> u64 {
    aligndrive_telemetry::nearest_rank(&mut v, 0.5)
}

fn ms(ns: u64) -> String {
    format!("{:.3}", ns as f64 / 1e6)
}

fn delta(off: u64, on: u64) -> String {
    format!("{:+.3}", (on as f64 - off as f64) / 1e6)
}

/// Runs the bench and returns the table.
pub fn run(args: &Args) -> anyhow::Result<String> {
    anyhow::ensure!(
        args.frames > 0 && args.rounds > 0,
        "frames and rounds must be positive"
    );
    let cfg = crate::load_config(Some(&args.config))?;
    let text = std::fs::read_to_string(&args.config)?;
    let base: toml::Table = text.parse()?;
    let work =
        std::env::temp_dir().join(format!("aligndrive-bench-tracing-{}", std::process::id()));
    std::fs::create_dir_all(&work)?;
    let mut cleanup = Cleanup(vec![work.clone()]);
    let exe = std::env::current_exe()?;
    let spec = RunSpec {
        exe: &exe,
        base: &base,
        cfg_path: &args.config,
        work: &work,
        prefix: &cfg.runtime.service_prefix,
        frames: args.frames,
    };
    let mut runs: [Vec<RunStats>; 2] = [Vec::new(), Vec::new()];
    for round in 0..args.rounds {
        let order = if round % 2 == 0 {
            [false, true]
        } else {
            [true, false]
        };
        for on in order {
            let r = one_run(&spec, round, on, &mut cleanup)?;
            runs[usize::from(on)].push(r);
        }
    }
    drop(cleanup);
    let med = |on: bool, f: &dyn Fn(&RunStats) -> Option<u64>| -> Option<u64> {
        let v: Vec<u64> = runs[usize::from(on)].iter().filter_map(f).collect();
        (!v.is_empty()).then(|| median(v))
    };
    let frames_on = med(true, &|r| Some(r.frames)).unwrap_or(0);
    let spans_on = med(true, &|r| Some(r.spans)).unwrap_or(0);
    let mut out = format!(
        "tracing bench: {}, {} frames per run, {} round(s) (median over rounds), {} cores\n\
         tracing on = `aligndrive run --trace`: {} spans recorded ({:.1} per frame)\n",
        args.config.display(),
        args.frames,
        args.rounds,
        std::thread::available_parallelism().map_or(0, usize::from),
        spans_on,
        spans_on as f64 / frames_on.max(1) as f64,
    );
    let mut t =
        aligndrive_table::TextTable::markdown(["metric", "off (ms)", "on (ms)", "delta (ms)"])
            .right_from(1);
    let mut sum = (0u64, 0u64);
    for s in Stage::ALL {
        let i = s.index();
        let (off, on) = (
            med(false, &|r| r.compute_p50[i]),
            med(true, &|r| r.compute_p50[i]),
        );
        let (a, b, d) = match (off, on) {
            (Some(a), Some(b)) => {
                sum.0 += a;
                sum.1 += b;
                (ms(a), ms(b), delta(a, b))
            }
            _ => ("-".into(), "-".into(), "-".into()),
        };
        t.row([format!("{} compute p50", s.name()), a, b, d]);
    }
    t.row([
        "sum of compute p50".to_owned(),
        ms(sum.0),
        ms(sum.1),
        delta(sum.0, sum.1),
    ]);
    for (name, f) in [
        (
            "end-to-end p50",
            (|r: &RunStats| Some(r.e2e_p50)) as fn(&RunStats) -> Option<u64>,
        ),
        ("end-to-end p99", |r: &RunStats| Some(r.e2e_p99)),
    ] {
        let (a, b) = (med(false, &f).unwrap_or(0), med(true, &f).unwrap_or(0));
        t.row([name.to_owned(), ms(a), ms(b), delta(a, b)]);
    }
    out.push_str(&t.to_string());
    let (e_off, e_on) = (
        med(false, &|r| Some(r.e2e_p50)).unwrap_or(0),
        med(true, &|r| Some(r.e2e_p50)).unwrap_or(0),
    );
    out.push_str(&format!(
        "per-frame overhead: end-to-end p50 {} ms ({:+.2} %), sum of compute p50 {} ms; \
         vehicle runs after control and is not in its window\n",
        delta(e_off, e_on),
        if e_off == 0 {
            0.0
        } else {
            (e_on as f64 - e_off as f64) / e_off as f64 * 100.0
        },
        delta(sum.0, sum.1)
    ));
    Ok(out)
}
