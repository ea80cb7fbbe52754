//! `aligndrive bench pipeline`: what the pipeline costs each model stage (issue 13 point 6).
//! Runs the three stages alone in one process (`aligndrive bench stages`, a subprocess, so
//! that neither side keeps the other's weights or caches) and the whole multi-process
//! pipeline (`aligndrive run`, control's end-of-run compute p50 per stage) in turns, a stage
//! bench before and after every pipeline run: B P B P ... P B. Each pipeline run is compared
//! with the geometric mean of the two benches around it, which cancels a speed change of the
//! machine that is linear over the three runs (a shared VM drifts by tens of percent within
//! minutes); the benches' own changes from one to the next are printed beside it as the
//! noise floor, and the verdict reads the nearest-rank median of the runs' ratios.

use std::path::PathBuf;
use std::process::Command;

use anyhow::Context as _;

use super::measured_run::{RunSpec, median, ms, one_run};
use crate::bench::MODEL_STAGES;

/// Arguments of `bench pipeline`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Configuration file (its copies for the runs are written beside it, then removed).
    #[arg(long, default_value = "config/default.toml")]
    pub config: PathBuf,
    /// Frames per pipeline run.
    #[arg(long, default_value_t = 12)]
    pub frames: u64,
    /// Frames per stage bench (after one warm-up).
    #[arg(long, default_value_t = 8)]
    pub iters: u64,
    /// Pipeline runs; each has a stage bench before and after it (runs + 1 benches in all).
    #[arg(long, default_value_t = 4)]
    pub runs: u32,
    /// The largest pipeline / bench ratio (the median over runs) the verdict line accepts.
    #[arg(long, default_value_t = 1.10)]
    pub within: f64,
}

/// Compute p50 per model stage (ns) of one run of either side.
type P50 = [u64; 3];

/// What the bench measured: `benches[i]` ran before `pipelines[i]`, `benches[i + 1]` after it.
struct Measured {
    /// The stage benches, `runs + 1` of them.
    benches: Vec<P50>,
    /// The pipeline runs.
    pipelines: Vec<P50>,
}

impl Measured {
    /// The stage bench's p50 of stage `k` around pipeline run `i`: the geometric mean of the
    /// benches before and after it.
    fn bracket(&self, i: usize, k: usize) -> f64 {
        (self.benches[i][k] as f64 * self.benches[i + 1][k] as f64).sqrt()
    }

    /// Pipeline run `i`'s p50 of stage `k` over its bracket (NaN where the bracket is 0).
    fn ratio(&self, i: usize, k: usize) -> f64 {
        let b = self.bracket(i, k);
        if b > 0.0 {
            self.pipelines[i][k] as f64 / b
        } else {
            f64::NAN
        }
    }
}

/// The nearest-rank median of ratios (computed by the project's percentile engine on parts
/// per million; NaN where any ratio is not finite).
fn median_ratio(ratios: &[f64]) -> f64 {
    if ratios.iter().any(|r| !r.is_finite() || *r < 0.0) {
        return f64::NAN;
    }
    median(ratios.iter().map(|r| (r * 1e6).round() as u64).collect()) as f64 / 1e6
}

/// Runs `aligndrive bench stages` as a subprocess and reads its p50s back.
fn stage_bench(exe: &std::path::Path, args: &Args, json: &std::path::Path) -> anyhow::Result<P50> {
    eprintln!("bench: aligndrive bench stages ({} frames)", args.iters);
    let out = Command::new(exe)
        .args(["bench", "stages", "--config"])
        .arg(&args.config)
        .arg("--iters")
        .arg(args.iters.to_string())
        .arg("--stats-json")
        .arg(json)
        .output()
        .with_context(|| format!("starting {}", exe.display()))?;
    anyhow::ensure!(
        out.status.success(),
        "aligndrive bench stages failed ({}):\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(json).with_context(|| format!("reading {}", json.display()))?,
    )?;
    let mut p50 = [0u64; 3];
    for (slot, s) in p50.iter_mut().zip(MODEL_STAGES) {
        *slot = v[s.name()]["p50_ns"]
            .as_u64()
            .with_context(|| format!("{}: no p50_ns for {}", json.display(), s.name()))?;
    }
    Ok(p50)
}

/// The table of the runs and the verdict against `within`.
fn report(args: &Args, m: &Measured) -> String {
    let runs = m.pipelines.len();
    let mut head = vec!["stage".to_owned()];
    for i in 0..runs {
        head.push(format!("run {}: pipeline / benches around it, ms", i + 1));
    }
    head.push("pipeline / bench, median".to_owned());
    head.push("bench to next bench".to_owned());
    let mut t = aligndrive_table::TextTable::markdown(head).right_from(1);
    let mut worst = 0.0f64;
    let mut all_timed = true;
    let mut noise = 0.0f64;
    for (k, s) in MODEL_STAGES.iter().enumerate() {
        let mut row = vec![s.name().to_owned()];
        let mut ratios = Vec::with_capacity(runs);
        for i in 0..runs {
            let r = m.ratio(i, k);
            ratios.push(r);
            row.push(format!(
                "{} / ({}, {}) = {r:.2}",
                ms(m.pipelines[i][k]),
                ms(m.benches[i][k]),
                ms(m.benches[i + 1][k]),
            ));
        }
        let r = median_ratio(&ratios);
        // A stage without a time (NaN) never passes the verdict.
        all_timed &= r.is_finite();
        worst = worst.max(r);
        let steps: Vec<f64> = m
            .benches
            .windows(2)
            .map(|w| w[1][k] as f64 / w[0][k].max(1) as f64)
            .collect();
        let (lo, hi) = steps.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), x| {
            (lo.min(*x), hi.max(*x))
        });
        noise = noise.max((hi - 1.0).max(1.0 - lo));
        row.push(format!("**{r:.2}**"));
        row.push(format!("{lo:.2}-{hi:.2}"));
        t.row(row);
    }
    let verdict = if all_timed && worst <= args.within {
        format!(
            "every stage at or below {:.2}x its own benchmark (median over the runs)",
            args.within
        )
    } else {
        format!(
            "NOT every stage at or below {:.2}x its own benchmark (median over the runs: worst \
             {worst:.2})",
            args.within
        )
    };
    format!(
        "pipeline bench: {}, {runs} pipeline run(s) of {} frames, each between two stage benches \
         of {} frames, {} cores (compute p50, nearest-rank; a run against the geometric mean \
         of the benches around it)\n{t}{verdict}; the stage bench alone moved by up to {:.0} % \
         from one bench to the next\n",
        args.config.display(),
        args.frames,
        args.iters,
        std::thread::available_parallelism().map_or(0, usize::from),
        noise * 100.0,
    )
}

/// Runs the bench and returns the table.
pub fn run(args: &Args) -> anyhow::Result<String> {
    anyhow::ensure!(
        args.frames > 0 && args.iters > 0 && args.runs > 0,
        "--frames, --iters and --runs must be positive"
    );
    let (spec, mut cleanup) = RunSpec::prepare(&args.config, args.frames, "pipeline")?;
    let bench = |i: u32| stage_bench(&spec.exe, args, &spec.work.join(format!("stages-{i}.json")));
    let mut m = Measured {
        benches: vec![bench(0)?],
        pipelines: Vec::new(),
    };
    for i in 0..args.runs {
        let tag = format!("bp{}-{i}", std::process::id());
        let r = one_run(&spec, &tag, false, &mut cleanup)?;
        let mut p = [0u64; 3];
        for (slot, s) in p.iter_mut().zip(MODEL_STAGES) {
            *slot = r.compute_p50[s.index()]
                .with_context(|| format!("the pipeline reported no {} frame", s.name()))?;
        }
        m.pipelines.push(p);
        m.benches.push(bench(i + 1)?);
    }
    drop(cleanup);
    Ok(report(args, &m))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(within: f64) -> Args {
        Args {
            config: "config/tiny.toml".into(),
            frames: 1,
            iters: 1,
            runs: 3,
            within,
        }
    }

    #[test]
    fn each_run_is_compared_with_the_benches_around_it_and_the_verdict_reads_the_median() {
        let ms = |v: u64| v * 1_000_000;
        // perception: benches 10, 10, 40, 40 ms; the pipeline 10, 30, 40 ms between them:
        // ratios 10 / 10, 30 / sqrt(10 · 40) = 1.5 and 40 / 40, median 1.0.
        let m = Measured {
            benches: [10, 10, 40, 40].map(|b| [ms(b), ms(2), ms(3)]).to_vec(),
            pipelines: [10, 30, 40].map(|p| [ms(p), ms(2), ms(3)]).to_vec(),
        };
        let out = report(&args(1.10), &m);
        assert!(out.contains("30.000 / (10.000, 40.000) = 1.50"), "{out}");
        let row = out.lines().find(|l| l.starts_with("| perception")).unwrap();
        let cells: Vec<&str> = row.split('|').map(str::trim).collect();
        assert_eq!(cells[5..7], ["**1.00**", "1.00-4.00"], "{out}");
        assert!(out.contains("every stage at or below 1.10x"), "{out}");
        assert!(out.contains("moved by up to 300 %"), "{out}");
        let out = report(&args(0.95), &m);
        assert!(
            out.contains("NOT every stage at or below 0.95x") && out.contains("worst 1.00"),
            "{out}"
        );
    }

    #[test]
    fn a_stage_without_time_fails_the_verdict() {
        let m = Measured {
            benches: vec![[0, 1, 1], [0, 1, 1]],
            pipelines: vec![[5, 1, 1]],
        };
        let out = report(&args(1.10), &m);
        assert!(out.contains("NOT every stage"), "{out}");
    }

    #[test]
    fn the_median_of_ratios_is_nearest_rank() {
        assert_eq!(median_ratio(&[1.2, 0.9, 1.0, 1.5]), 1.0);
        assert!(median_ratio(&[1.0, f64::NAN]).is_nan());
    }
}
