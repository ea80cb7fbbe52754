//! `aligndrive bench pipeline` end to end at `config/tiny.toml`: one real pipeline run between
//! two stage benches (all subprocesses), every model stage timed on both sides. The
//! times themselves are not asserted (a benchmark, not a timed test); the table's shape is.

use std::process::Command;

use aligndrive_testkit::pipeline::{describe_output, tiny};

#[test]
fn bench_pipeline_times_every_model_stage_in_the_pipeline_and_alone() {
    let tc = tiny("benchpipe", &[]);
    let out = Command::new(env!("CARGO_BIN_EXE_aligndrive"))
        .args(["bench", "pipeline", "--config"])
        .arg(&tc.path)
        .args(["--frames", "4", "--iters", "2", "--runs", "1"])
        .output()
        .expect("start aligndrive");
    tc.cleanup();
    let text = describe_output(&out);
    assert!(out.status.success(), "{text}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    for stage in ["perception", "drive_path", "longitudinal"] {
        let row = stdout
            .lines()
            .find(|l| l.starts_with(&format!("| {stage} ")))
            .unwrap_or_else(|| panic!("no row for {stage}:\n{text}"));
        // "| stage | P / (B0, B1) = R | **R** | lo-hi |": the run's pipeline p50 and the
        // benches' around it, in ms
        let cell = row.split('|').nth(2).unwrap_or_default();
        let (times, ratio) = cell.split_once('=').unwrap_or_else(|| panic!("{row}"));
        let (p, benches) = times.split_once('/').unwrap_or_else(|| panic!("{row}"));
        let benches = benches.trim().trim_start_matches('(').trim_end_matches(')');
        let (b0, b1) = benches.split_once(',').unwrap_or_else(|| panic!("{row}"));
        let ms = |s: &str| {
            s.trim()
                .parse::<f64>()
                .unwrap_or_else(|e| panic!("{row}: {e}"))
        };
        assert!(
            ms(p) > 0.0 && ms(b0) > 0.0 && ms(b1) > 0.0,
            "{stage}: {row}"
        );
        assert!(ms(ratio).is_finite(), "{stage}: {row}");
    }
    assert!(
        stdout.contains("its own benchmark (median over the runs"),
        "{text}"
    );
}
