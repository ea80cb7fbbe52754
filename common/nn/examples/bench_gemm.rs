//! The portable packed GEMM ([`aligndrive_nn::gemm_portable`], the sequential product off
//! x86_64) against faer's sequential matmul on one thread, on one square row-major product:
//! how far the portable path is from an optimized kernel *on this machine* (on x86 faer runs
//! its AVX2/AVX-512 kernels, the portable one whatever LLVM makes of plain Rust for the build's
//! target features, so this does not measure aarch64).
//!
//! `cargo run --release -p aligndrive-nn --example bench_gemm -- --size 1024 --reps 5`
//!
//! Prints the median time over `--reps` runs of each (run in turn within every repetition, so
//! both see the same load), GFLOP/s (2·m·k·n), their ratio, the largest difference between the
//! two results, and the load average at start and end. Not a test: nothing is asserted.

use std::time::Instant;

use aligndrive_nn::gemm_portable;
use clap::Parser;
use faer::{Accum, MatMut, MatRef, Par};

/// Command line.
#[derive(Parser, Debug)]
struct Args {
    /// m = k = n of the product.
    #[arg(long, default_value_t = 1024)]
    size: usize,
    /// Timed repetitions of each kernel (the median is reported).
    #[arg(long, default_value_t = 5)]
    reps: usize,
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unavailable".into())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let args = Args::parse();
    let n = args.size.max(1);
    let load_start = loadavg();
    let a: Vec<f32> = (0..n * n)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    let b: Vec<f32> = (0..n * n)
        .map(|i| ((i * 104_729) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    let (mut c_portable, mut c_faer) = (vec![0.0f32; n * n], vec![0.0f32; n * n]);
    let lhs = MatRef::from_row_major_slice(&a, n, n);
    let rhs = MatRef::from_row_major_slice(&b, n, n);
    let mut portable = || {
        gemm_portable::gemm(
            MatMut::from_row_major_slice_mut(&mut c_portable, n, n),
            Accum::Replace,
            lhs,
            rhs,
        )
    };
    let mut faer_seq = || {
        faer::linalg::matmul::matmul(
            MatMut::from_row_major_slice_mut(&mut c_faer, n, n),
            Accum::Replace,
            lhs,
            rhs,
            1.0f32,
            Par::Seq,
        )
    };
    // Warm-up: grows the packing buffers of both.
    portable();
    faer_seq();
    let (mut tp, mut tf) = (Vec::new(), Vec::new());
    for _ in 0..args.reps.max(1) {
        let t = Instant::now();
        portable();
        tp.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        faer_seq();
        tf.push(t.elapsed().as_secs_f64());
    }
    let (tp, tf) = (median(tp), median(tf));
    let flops = 2.0 * (n as f64).powi(3);
    let diff = c_portable
        .iter()
        .zip(&c_faer)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    println!(
        "bench_gemm: {n}x{n}x{n} fp32 row-major, 1 thread, {} reps (median), {}, load average at start {load_start}",
        args.reps.max(1),
        std::env::consts::ARCH
    );
    println!(
        "portable  {:9.2} ms  {:7.1} GFLOP/s",
        tp * 1e3,
        flops / tp / 1e9
    );
    println!(
        "faer      {:9.2} ms  {:7.1} GFLOP/s",
        tf * 1e3,
        flops / tf / 1e9
    );
    println!(
        "portable/faer time {:.2}x, max |portable - faer| = {diff:.2e}, load average at end {}",
        tp / tf,
        loadavg()
    );
}
