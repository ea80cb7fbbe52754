//! The camera's JPEG round trip on one 1600x900 BGR frame at quality 20, one thread: the AVX2
//! build against the baseline x86-64 one, alternated frame by frame, nearest-rank medians.
//! The two must give the same bytes (checked every frame).
//!
//! `cargo run --release -p aligndrive-camera --example bench_jpeg -- [frames]`

use std::time::Instant;

use aligndrive_camera::jpeg::JpegRoundTrip;
use aligndrive_table::TextTable;

/// A camera-like frame: gradients, blocks and noise.
fn frame(w: usize, h: usize) -> Vec<u8> {
    let mut s = 1u32;
    (0..w * h * 3)
        .map(|k| {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let (p, c) = (k / 3, k % 3);
            let (x, y) = (p % w, p / w);
            (((x / 7 + y / 5 + c * 50 + ((x / 64 + y / 48) % 3) * 60) % 256) as u32 ^ (s >> 29))
                as u8
        })
        .collect()
}

/// Nearest-rank median, minimum and maximum of `v` (sorted here).
fn summary(v: &mut [f64]) -> (f64, f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[v.len().div_ceil(2) - 1], v[0], v[v.len() - 1])
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let frames: usize = match std::env::args().nth(1) {
        Some(a) => a
            .parse()
            .map_err(|e| format!("frames must be a positive count, got {a:?}: {e}"))?,
        None => 21,
    };
    if frames == 0 {
        return Err("frames must be at least 1".into());
    }
    let (w, h) = (1600, 900);
    let src = frame(w, h);
    let mut builds = [
        ("AVX2 (picked at run time)", JpegRoundTrip::new(20, w, h)?),
        (
            "baseline x86-64 (SSE2)",
            JpegRoundTrip::new(20, w, h)?.with_avx2(false),
        ),
    ];
    let mut out = [vec![0u8; src.len()], vec![0u8; src.len()]];
    let mut times = [Vec::new(), Vec::new()];
    for k in 0..=frames {
        for (i, (_, rt)) in builds.iter_mut().enumerate() {
            let t = Instant::now();
            rt.run(&src, &mut out[i])?;
            if k > 0 {
                times[i].push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        if out[0] != out[1] {
            return Err("the AVX2 and the baseline builds gave different bytes".into());
        }
    }
    let err = out[0]
        .iter()
        .zip(&src)
        .map(|(a, b)| f64::from(a.abs_diff(*b)))
        .sum::<f64>()
        / src.len() as f64;
    println!(
        "JPEG q20 round trip of one {w}x{h} BGR frame, 1 thread, {frames} frames after one of \
         warm-up (mean abs error to the source {err:.3})"
    );
    let mut table = TextTable::markdown(["build", "median ms", "min ms", "max ms"]).right_from(1);
    for ((name, _), t) in builds.iter().zip(&mut times) {
        let (med, lo, hi) = summary(t);
        table.row([
            name.to_string(),
            format!("{med:.1}"),
            format!("{lo:.1}"),
            format!("{hi:.1}"),
        ]);
    }
    println!("{table}");
    Ok(())
}
