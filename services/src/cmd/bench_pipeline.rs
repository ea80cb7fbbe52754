//! `aligndrive bench pipeline`: what the pipeline costs each model stage (issue 13 point 6).
//! Runs `pairs` pairs of the whole multi-process pipeline (`aligndrive run`, control's
//! end-of-run compute p50 per stage) and the three stages alone in one process
//! (`aligndrive bench stages`, a subprocess too, so that neither side keeps the other's
//! weights or caches), alternating which goes first, and prints each stage's p50 in both per
//! pair, the ratio per pair and the ratio of the medians over pairs. On a machine whose speed
//! drifts (a shared VM) one pair cannot separate a pipeline cost from a speed change between
//! its two halves; alternated pairs and medians can.

use std::path::PathBuf;
use std::process::Command;

use aligndrive_contracts::Stage;
use anyhow::Context as _;

use super::measured_run::{RunSpec, median, ms, one_run};

/// The model stages both sides time, by name in `bench stages`' JSON.
const MODEL_STAGES: [Stage; 3] = [Stage::Perception, Stage::DrivePath, Stage::Longitudinal];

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
    /// Pairs (the pipeline first in even pairs, the stage bench first in odd ones).
    #[arg(long, default_value_t = 4)]
    pub pairs: u32,
    /// The largest pipeline / bench ratio (of the medians) the verdict line accepts.
    #[arg(long, default_value_t = 1.10)]
    pub within: f64,
}

/// One pair's compute p50 per model stage (ns): `[pipeline, bench]`.
type Pair = [[u64; 3]; 2];

/// Runs `aligndrive bench stages` as a subprocess and reads its p50s back.
fn stage_bench(
    exe: &std::path::Path,
    args: &Args,
    json: &std::path::Path,
) -> anyhow::Result<[u64; 3]> {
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

/// `a / b`, or NaN where `b` is 0.
fn ratio(a: u64, b: u64) -> f64 {
    if b == 0 {
        f64::NAN
    } else {
        a as f64 / b as f64
    }
}

/// The table of `pairs` and the verdict against `within`.
fn report(args: &Args, pairs: &[Pair]) -> String {
    let mut head = vec!["stage".to_owned()];
    for i in 0..pairs.len() {
        head.push(format!("pair {} pipeline / bench ms", i + 1));
    }
    head.push("medians ms".to_owned());
    head.push("pipeline / bench".to_owned());
    let mut t = aligndrive_table::TextTable::markdown(head).right_from(1);
    let mut worst = 0.0f64;
    for (k, s) in MODEL_STAGES.iter().enumerate() {
        let mut row = vec![s.name().to_owned()];
        for p in pairs {
            row.push(format!(
                "{} / {} = {:.2}",
                ms(p[0][k]),
                ms(p[1][k]),
                ratio(p[0][k], p[1][k])
            ));
        }
        let (mp, mb) = (
            median(pairs.iter().map(|p| p[0][k]).collect()),
            median(pairs.iter().map(|p| p[1][k]).collect()),
        );
        let r = ratio(mp, mb);
        worst = worst.max(r);
        row.push(format!("{} / {}", ms(mp), ms(mb)));
        row.push(format!("{r:.2}"));
        t.row(row);
    }
    let verdict = if worst <= args.within {
        format!(
            "every stage within {:.0} % on the medians",
            (args.within - 1.0) * 100.0
        )
    } else {
        format!(
            "NOT within {:.0} % on the medians (worst {worst:.2})",
            (args.within - 1.0) * 100.0
        )
    };
    format!(
        "pipeline bench: {}, {} frames per run, {} frames per stage bench, {} pair(s), {} cores \
         (compute p50, nearest-rank; medians over pairs)\n{t}{verdict}\n",
        args.config.display(),
        args.frames,
        args.iters,
        pairs.len(),
        std::thread::available_parallelism().map_or(0, usize::from),
    )
}

/// Runs the bench and returns the table.
pub fn run(args: &Args) -> anyhow::Result<String> {
    anyhow::ensure!(
        args.frames > 0 && args.iters > 0 && args.pairs > 0,
        "frames, iters and pairs must be positive"
    );
    let (spec, mut cleanup) = RunSpec::prepare(&args.config, args.frames, "pipeline")?;
    let mut pairs = Vec::new();
    for i in 0..args.pairs {
        let mut pair: Pair = [[0; 3]; 2];
        let order = if i % 2 == 0 { [0, 1] } else { [1, 0] };
        for side in order {
            if side == 0 {
                let tag = format!("bp{}-{i}", std::process::id());
                let r = one_run(&spec, &tag, false, &mut cleanup)?;
                for (k, s) in MODEL_STAGES.iter().enumerate() {
                    pair[0][k] = r.compute_p50[s.index()]
                        .with_context(|| format!("the pipeline reported no {} frame", s.name()))?;
                }
            } else {
                let json = spec.work.join(format!("stages-{i}.json"));
                pair[1] = stage_bench(&spec.exe, args, &json)?;
            }
        }
        pairs.push(pair);
    }
    drop(cleanup);
    Ok(report(args, &pairs))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(within: f64) -> Args {
        Args {
            config: "config/tiny.toml".into(),
            frames: 1,
            iters: 1,
            pairs: 3,
            within,
        }
    }

    #[test]
    fn the_verdict_reads_the_ratio_of_the_medians() {
        // perception: pipeline 10, 12, 30 ms (median 12) against 11, 10, 12 (median 11)
        let ms = |v: u64| v * 1_000_000;
        let pairs: Vec<Pair> = [(10, 11), (12, 10), (30, 12)]
            .iter()
            .map(|&(p, b)| [[ms(p), ms(1), ms(1)], [ms(b), ms(1), ms(1)]])
            .collect();
        let out = report(&args(1.10), &pairs);
        assert!(out.contains("12.000 / 11.000"), "{out}");
        assert!(out.contains("30.000 / 12.000 = 2.50"), "{out}");
        assert!(out.contains("every stage within 10 %"), "{out}");
        let out = report(&args(1.05), &pairs);
        assert!(
            out.contains("NOT within 5 % on the medians (worst 1.09)"),
            "{out}"
        );
    }
}
