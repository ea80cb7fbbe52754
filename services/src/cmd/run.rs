//! `aligndrive run`: every process of the table, the per-stage latency summary.

use std::path::PathBuf;
use std::time::Instant;

use aligndrive_contracts::Stage;
use aligndrive_runtime::launch::{self, LaunchOptions};

/// Arguments of `run`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Configuration file (default: the embedded paper configuration).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Frames the sensor emits (default: until SIGINT / SIGTERM).
    #[arg(long)]
    pub frames: Option<u64>,
    /// What-if scenario injected by the longitudinal stage, e.g.
    /// `insert@frame=40,role=threat,start=near,speed=6` (grammar: `--scenario help`).
    #[arg(long)]
    pub scenario: Option<String>,
    /// Fault plan for one process, `PROCESS=KIND[@key=value,...]` (repeatable, one per
    /// process), passed to that child's first start only; e.g. `longitudinal=crash@frame=40`.
    #[arg(long = "fault", value_name = "PLAN", long_help = aligndrive_faults::FAULT_HELP)]
    pub fault: Vec<String>,
    /// Record every process's spans and frame stamps and write a Chrome trace (Perfetto) here.
    #[arg(long, value_name = "FILE")]
    pub trace: Option<PathBuf>,
    /// Also write control's last latency statistics (the end-of-run table) as JSON here
    /// (`aligndrive_telemetry::stats_json`; `null` if control published none).
    #[arg(long, value_name = "FILE")]
    pub stats_json: Option<PathBuf>,
    /// Record every data topic into this MCAP file (a `record` process beside the pipeline;
    /// `aligndrive replay` and `aligndrive view` read it).
    #[arg(long, value_name = "FILE")]
    pub record: Option<PathBuf>,
    /// How `--record` records.
    #[command(flatten)]
    pub record_opts: super::record::RecordArgs,
}

/// One line per planned frame on stdout.
fn print_progress(p: &aligndrive_runtime::drive::FrameProgress) {
    println!("{p}");
}

/// Runs the pipeline and prints the summary.
pub fn exec(args: Args) -> anyhow::Result<()> {
    let cfg = crate::load_config(args.config.as_deref())?;
    let mut stage_args: [Vec<String>; aligndrive_contracts::STAGES] = Default::default();
    if let Some(s) = &args.scenario {
        if s == "help" {
            println!("{}", aligndrive_augment::scenario::GRAMMAR);
            return Ok(());
        }
        // Refuse a bad scenario before starting anything.
        let plan: aligndrive_augment::ScenarioPlan = s.parse()?;
        crate::scenario::ScenarioInjector::new(plan, &cfg)?;
        stage_args[Stage::Longitudinal.index()] = vec!["--scenario".into(), s.clone()];
    }
    // A malformed plan is refused before anything starts (the error quotes the grammar).
    for plan in aligndrive_faults::parse_flags(&args.fault)? {
        let a = &mut stage_args[plan.process.index()];
        a.push("--fault".into());
        a.push(plan.to_string());
    }
    let trace_dir = args.trace.as_ref().map(|t| crate::trace::parts_dir(t));
    if let Some(d) = &trace_dir {
        crate::trace::prepare(d)?;
        for a in stage_args.iter_mut() {
            a.push("--trace-dir".into());
            a.push(d.display().to_string());
        }
    }
    let opts = LaunchOptions {
        config_path: args.config.as_ref().map(std::path::absolute).transpose()?,
        frames: args.frames,
        bin_dir: launch::bin_dir(),
        stage_args,
        progress: Some(print_progress),
    };
    let recorder = match &args.record {
        Some(out) => Some(Recorder::start(
            args.config.as_deref(),
            out,
            &args.record_opts,
        )?),
        None => None,
    };
    let t0 = Instant::now();
    let result = launch::run(&cfg, &opts);
    if let Some(r) = recorder {
        r.finish()?;
    }
    if let (Some(t), Some(d)) = (&args.trace, &trace_dir) {
        let s = crate::trace::write(t, d)?;
        println!(
            "trace {}: {} frames, {} stage slices, {} flows, {} spans",
            t.display(),
            s.frames,
            s.stage_slices,
            s.flow_links,
            s.spans
        );
    }
    let summary = result?;
    if let Some(p) = &args.stats_json {
        let v = summary
            .stats
            .as_ref()
            .map_or(serde_json::Value::Null, aligndrive_telemetry::stats_json);
        std::fs::write(p, format!("{v:#}\n"))
            .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
    }
    println!("{summary}");
    println!("run took {:.1} s", t0.elapsed().as_secs_f64());
    Ok(())
}

/// The `aligndrive record` child of `run --record`.
struct Recorder {
    child: std::process::Child,
    output: Option<std::thread::JoinHandle<()>>,
}

impl Recorder {
    /// Starts the recorder and waits until it is subscribed (before any stage starts, so the
    /// recording begins with the first frame).
    fn start(
        config: Option<&std::path::Path>,
        out: &std::path::Path,
        opts: &super::record::RecordArgs,
    ) -> anyhow::Result<Self> {
        use std::io::BufRead;
        let mut c = std::process::Command::new(std::env::current_exe()?);
        c.arg("record").arg("--output").arg(out);
        if let Some(p) = config {
            c.arg("--config").arg(p);
        }
        c.args(opts.to_flags()).stdout(std::process::Stdio::piped());
        let mut child = c
            .spawn()
            .map_err(|e| anyhow::anyhow!("cannot start the recorder: {e}"))?;
        let Some(stdout) = child.stdout.take() else {
            anyhow::bail!("the recorder's output is not readable");
        };
        let mut lines = std::io::BufReader::new(stdout).lines();
        loop {
            match lines.next() {
                Some(Ok(l)) if l.starts_with(super::record::READY_LINE) => {
                    println!("{l}");
                    break;
                }
                Some(Ok(l)) => println!("{l}"),
                Some(Err(e)) => anyhow::bail!("the recorder's output: {e}"),
                None => {
                    let st = child.wait()?;
                    anyhow::bail!(
                        "the recorder exited before subscribing ({st}); see its log above"
                    )
                }
            }
        }
        // The rest of its output (the counters at the end) goes to ours.
        let output = std::thread::spawn(move || {
            for l in lines.map_while(Result::ok) {
                println!("{l}");
            }
        });
        Ok(Self {
            child,
            output: Some(output),
        })
    }

    /// Stops the recorder (SIGTERM: it drains, closes the file and prints its counters).
    fn finish(mut self) -> anyhow::Result<()> {
        // SAFETY: kill(2) on the child this process started and has not reaped.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let st = self.child.wait()?;
        if let Some(h) = self.output.take() {
            let _ = h.join();
        }
        anyhow::ensure!(
            st.success(),
            "the recorder failed ({st}); see its log above"
        );
        Ok(())
    }
}
