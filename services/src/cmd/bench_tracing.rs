//! `aligndrive bench tracing`: what span recording costs the pipeline. Runs the whole
//! multi-process pipeline (`aligndrive run`) with tracing off and on (`--trace`: every
//! process records its spans and frame stamps) in the same invocation, alternating the order
//! per round, each run on its own service prefix, and compares control's end-of-run
//! statistics (`--stats-json`): per-stage compute p50 and end-to-end p50/p99, and the
//! per-frame overhead.

use std::path::PathBuf;

use aligndrive_contracts::Stage;

use super::measured_run::{RunSpec, RunStats, median, ms, one_run};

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

fn delta(off: u64, on: u64) -> String {
    format!("{:+.3}", (on as f64 - off as f64) / 1e6)
}

/// Runs the bench and returns the table.
pub fn run(args: &Args) -> anyhow::Result<String> {
    anyhow::ensure!(
        args.frames > 0 && args.rounds > 0,
        "frames and rounds must be positive"
    );
    let (spec, mut cleanup) = RunSpec::prepare(&args.config, args.frames, "tracing")?;
    let mut runs: [Vec<RunStats>; 2] = [Vec::new(), Vec::new()];
    for round in 0..args.rounds {
        let order = if round % 2 == 0 {
            [false, true]
        } else {
            [true, false]
        };
        for on in order {
            let tag = format!(
                "bt{}-{}{round}",
                std::process::id(),
                if on { "on" } else { "off" }
            );
            let r = one_run(&spec, &tag, on, &mut cleanup)?;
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
