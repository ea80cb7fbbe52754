//! Shared by `bench_perception` and `bench_planning`: per-span wall time from the graph's own
//! tracing spans (a `tracing-subscriber` layer, no change to the graph), the torch reference
//! run (spawned, JSON back) and the side-by-side table.

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;
use std::time::Instant;

use tracing::span::{Attributes, Id};
use tracing::{Subscriber, field};
use tracing_subscriber::layer::{Context, Layer, SubscriberExt};
use tracing_subscriber::registry::LookupSpan;

/// Command line shared by `bench_perception` and `bench_planning`.
#[derive(Debug, clap::Parser)]
pub struct BenchArgs {
    /// Configurations to benchmark, comma separated.
    #[arg(
        long = "configs",
        alias = "config",
        value_delimiter = ',',
        default_values = ["config/default.toml", "config/small.toml"]
    )]
    pub configs: Vec<PathBuf>,
    /// Timed repetitions (frames for perception, calls for planning); default per benchmark.
    #[arg(long, visible_aliases = ["frames", "iters"])]
    pub repeats: Option<usize>,
    /// Untimed warm-up repetitions; default per benchmark.
    #[arg(long)]
    pub warmup: Option<usize>,
    /// Threads of each side (rayon pool here, torch's there).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Skip the torch reference even where it is installed.
    #[arg(long)]
    pub no_torch: bool,
    /// fp32 FMA peak of all `--threads` threads, GFLOP/s, for the "% of peak" columns;
    /// measured at start when not given (`aligndrive_nn::peak`: register-only FMA chains on
    /// the packed kernels' vector unit, all threads at once, the best of three probes).
    #[arg(long)]
    pub peak_gflops: Option<f64>,
    /// `bench_planning` only: rounds of torch and Rust, alternating which goes first (T R, R T,
    /// T R, …); each row's ratio is the median over the rounds of that round's torch/Rust, so
    /// that the machine's drift between the two sides' runs cancels.
    #[arg(long, default_value_t = 1)]
    pub rounds: usize,
}

/// The 1, 5 and 15 minute load averages (`/proc/loadavg`), or "?" where unreadable.
pub fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg").map_or("?".into(), |s| {
        s.split_whitespace().take(3).collect::<Vec<_>>().join(" ")
    })
}

impl BenchArgs {
    /// The fp32 peak for the "% of peak" columns: `--peak-gflops`, or measured now on
    /// `--threads` threads (NaN where no vector FMA kernel runs); printed with its source.
    pub fn peak(&self) -> f64 {
        if let Some(p) = self.peak_gflops {
            println!("fp32 peak: {p:.0} GFLOP/s (--peak-gflops)");
            return p;
        }
        // The best of three probes: this VM runs in speed phases, and one probe in a slow
        // moment would set the ceiling too low.
        let best = (0..3)
            .filter_map(|_| aligndrive_nn::peak::fma_peak_gflops(self.threads.max(1), 20_000_000))
            .max_by(|a, b| a.gflops.total_cmp(&b.gflops));
        match best {
            Some(p) => {
                println!(
                    "fp32 peak: {:.0} GFLOP/s measured now (best of 3 probes; {}, {} threads, load average {})",
                    p.gflops,
                    p.unit,
                    self.threads.max(1),
                    load_average()
                );
                p.gflops
            }
            None => {
                println!("fp32 peak: not measured (no vector FMA kernel on this CPU)");
                f64::NAN
            }
        }
    }

    /// Parses the command line and sizes the global rayon pool.
    pub fn init() -> Self {
        let a = <Self as clap::Parser>::parse();
        if let Err(e) = rayon::ThreadPoolBuilder::new()
            .num_threads(a.threads.max(1))
            .build_global()
        {
            eprintln!("warning: rayon pool: {e}");
        }
        a
    }
}

/// Accumulated milliseconds per key since the last [`take`].
static TIMES: Mutex<BTreeMap<String, f64>> = Mutex::new(BTreeMap::new());

/// Span name → table key; a numeric field named `index_field` is appended as `.b{n}`.
pub struct SpanTimer {
    pub spans: &'static [(&'static str, &'static str)],
    pub index_field: &'static str,
}

struct Key(String);
struct Start(Instant);

struct FieldU64<'a>(&'a str, Option<u64>);

impl field::Visit for FieldU64<'_> {
    fn record_u64(&mut self, f: &field::Field, v: u64) {
        if f.name() == self.0 {
            self.1 = Some(v);
        }
    }
    fn record_i64(&mut self, f: &field::Field, v: i64) {
        if f.name() == self.0 {
            self.1 = u64::try_from(v).ok();
        }
    }
    fn record_debug(&mut self, _: &field::Field, _: &dyn std::fmt::Debug) {}
}

impl<S: Subscriber + for<'a> LookupSpan<'a>> Layer<S> for SpanTimer {
    fn on_new_span(&self, attrs: &Attributes<'_>, id: &Id, ctx: Context<'_, S>) {
        let name = attrs.metadata().name();
        let Some(&(_, key)) = self.spans.iter().find(|(n, _)| *n == name) else {
            return;
        };
        let mut v = FieldU64(self.index_field, None);
        attrs.record(&mut v);
        let key = match v.1 {
            Some(i) if !self.index_field.is_empty() => format!("{key}.b{i}"),
            _ => key.to_string(),
        };
        if let Some(span) = ctx.span(id) {
            span.extensions_mut().replace(Key(key));
        }
    }
    fn on_enter(&self, id: &Id, ctx: Context<'_, S>) {
        if let Some(span) = ctx.span(id) {
            let mut ext = span.extensions_mut();
            if ext.get_mut::<Key>().is_some() {
                ext.replace(Start(Instant::now()));
            }
        }
    }
    fn on_exit(&self, id: &Id, ctx: Context<'_, S>) {
        let now = Instant::now();
        if let Some(span) = ctx.span(id) {
            let ext = span.extensions();
            if let (Some(Key(k)), Some(Start(t))) = (ext.get::<Key>(), ext.get::<Start>()) {
                let ms = (now - *t).as_secs_f64() * 1e3;
                *TIMES
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .entry(k.clone())
                    .or_default() += ms;
            }
        }
    }
}

/// Installs the timer as the global subscriber (once per process).
pub fn install(timer: SpanTimer) {
    let sub = tracing_subscriber::registry().with(timer);
    tracing::subscriber::set_global_default(sub).expect("no other global subscriber");
}

/// The accumulated times since the last call (and resets them).
pub fn take() -> BTreeMap<String, f64> {
    std::mem::take(&mut *TIMES.lock().unwrap_or_else(|e| e.into_inner()))
}

pub fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// Per-key samples → medians.
#[derive(Default)]
pub struct Samples(pub BTreeMap<String, Vec<f64>>);

impl Samples {
    pub fn push(&mut self, key: &str, ms: f64) {
        self.0.entry(key.to_string()).or_default().push(ms);
    }
    pub fn medians(&self) -> BTreeMap<String, f64> {
        self.0.iter().map(|(k, v)| (k.clone(), median(v))).collect()
    }
}

pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `tests/reference/.venv/bin/python` if it exists.
pub fn torch_python() -> Option<PathBuf> {
    let py = repo_root().join("tests/reference/.venv/bin/python");
    py.exists().then_some(py)
}

/// Runs `python script args.. --json OUT` and returns its `median_ms` map plus the whole JSON.
pub fn run_torch(
    py: &Path,
    script: &str,
    args: &[String],
    json: &Path,
) -> Result<(BTreeMap<String, f64>, serde_json::Value), String> {
    let script = repo_root().join("tests/reference").join(script);
    let status = Command::new(py)
        .arg(&script)
        .args(args)
        .arg("--json")
        .arg(json)
        .status()
        .map_err(|e| format!("cannot run {}: {e}", py.display()))?;
    if !status.success() {
        return Err(format!("{} exited with {status}", script.display()));
    }
    let text = std::fs::read_to_string(json).map_err(|e| format!("{}: {e}", json.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| e.to_string())?;
    let med = v["median_ms"]
        .as_object()
        .ok_or("torch JSON lacks median_ms")?
        .iter()
        .filter_map(|(k, x)| x.as_f64().map(|x| (k.clone(), x)))
        .collect();
    Ok((med, v))
}

/// What one torch run of a benchmark script needs: the same config, weights and repetitions.
pub struct TorchRun<'a> {
    /// The venv's python.
    pub python: &'a Path,
    /// Script under `tests/reference/`.
    pub script: &'a str,
    /// The configuration file.
    pub config: &'a Path,
    /// The weights both sides use (saved to `dir/weights.safetensors`).
    pub weights: &'a aligndrive_nn::WeightSource,
    /// Scratch directory.
    pub dir: &'a Path,
    /// The script's repetition flag and count (`--frames 3`, `--iters 20`).
    pub repeats: (&'a str, usize),
    /// Untimed warm-up repetitions.
    pub warmup: usize,
    /// Torch threads.
    pub threads: usize,
    /// Further arguments of the script (e.g. `--variants`).
    pub extra: &'a [&'a str],
}

impl TorchRun<'_> {
    /// Saves the weights, runs the script (which writes the inputs it generated to
    /// `dir/inputs.safetensors`, so the Rust side uses the same ones) and returns torch's
    /// medians, its JSON report and the inputs' path.
    pub fn run(&self) -> Result<(BTreeMap<String, f64>, serde_json::Value, PathBuf), String> {
        let w = self.dir.join("weights.safetensors");
        let inputs = self.dir.join("inputs.safetensors");
        self.weights
            .save_safetensors(&w)
            .map_err(|e| e.to_string())?;
        let args: Vec<String> = vec![
            "--config".into(),
            self.config.display().to_string(),
            "--weights".into(),
            w.display().to_string(),
            self.repeats.0.into(),
            self.repeats.1.to_string(),
            "--warmup".into(),
            self.warmup.to_string(),
            "--threads".into(),
            self.threads.to_string(),
            "--inputs-out".into(),
            inputs.display().to_string(),
        ];
        let args: Vec<String> = args
            .into_iter()
            .chain(self.extra.iter().map(|a| a.to_string()))
            .collect();
        let (med, json) = run_torch(
            self.python,
            self.script,
            &args,
            &self.dir.join("torch.json"),
        )?;
        Ok((med, json, inputs))
    }
}

/// A scratch directory under the system temp dir (removed by the caller).
pub fn scratch_dir(tag: &str) -> Result<PathBuf, String> {
    let d = std::env::temp_dir().join(format!("aligndrive-bench-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&d).map_err(|e| format!("{}: {e}", d.display()))?;
    Ok(d)
}

/// One configuration's column group: Rust medians and (if it ran) torch's.
pub struct Column {
    pub name: String,
    pub rust: BTreeMap<String, f64>,
    pub torch: Option<BTreeMap<String, f64>>,
    /// torch/Rust per key when it is not `torch / rust` (the median of rounds' ratios).
    pub ratio: Option<BTreeMap<String, f64>>,
}

/// Prints a markdown table, one row per `(key, label)`, per column group `Rust ms | torch ms |
/// torch/Rust` side by side; `—` where a module does not exist (e.g. block 5 of small.toml) or
/// torch did not run.
pub fn print_table(title: &str, keys: &[(String, String)], cols: &[Column]) {
    println!("\n{title}\n");
    let mut head = vec!["module".to_owned()];
    for c in cols {
        head.extend([
            format!("{} Rust ms", c.name),
            format!("{} torch ms", c.name),
            "torch/Rust".to_owned(),
        ]);
    }
    let mut t = aligndrive_table::TextTable::markdown(head).right_from(1);
    let f = |v: Option<f64>| {
        v.map_or("—".to_string(), |v| {
            if v.abs() < 1.0 {
                format!("{v:.3}")
            } else {
                format!("{v:.1}")
            }
        })
    };
    for (key, label) in keys {
        let mut row = vec![label.clone()];
        for c in cols {
            let r = c.rust.get(key).copied();
            let tq = c.torch.as_ref().and_then(|t| t.get(key).copied());
            let given = c.ratio.as_ref().and_then(|m| m.get(key).copied());
            let ratio = match (given, r, tq) {
                (Some(q), _, _) => format!("{q:.2}x"),
                (None, Some(r), Some(tq)) if r > 0.0 => format!("{:.2}x", tq / r),
                _ => "—".into(),
            };
            row.extend([f(r), f(tq), ratio]);
        }
        t.row(row);
    }
    print!("{t}");
}
