//! Old vs new convolution kernels on the ResNet-50 trunk's and the FPN's conv shapes at batch 6
//! (6 cameras of 3 x 352 x 640), side by side in one run:
//!
//! - **old**: the portable path ([`Conv2d::forward_portable`]: bias fill, im2col, faer GEMM)
//!   per camera, plus the separate ReLU / residual passes the backbone makes;
//! - **new**: [`Conv2d::forward_fused`] on all 6 cameras at once (packed AVX-512 or AVX2 GEMM, bias +
//!   residual + ReLU fused into the store, Winograd F(2,3) for the 3x3 stride-1 convs; falls
//!   back to the old path without either);
//! - **direct** (3x3 stride-1 shapes only): the same with Winograd off (`with_winograd(false)`);
//! - **F4** (3x3 stride-1 shapes only): the same with Winograd F(4x4, 3x3)
//!   (`with_winograd_tile(WinogradTile::F4)`), and its largest difference from the direct
//!   sum relative to the output's largest value (`F4 err`);
//! - **bf16**: the same conv with `with_precision(Precision::Bf16)` (bf16 inputs, fp32 sums, on
//!   AVX512-BF16; `-` where the CPU has no bf16 kernel), and `new/bf16`.
//!
//! GFLOP/s count the direct convolution's FLOPs (2·MACs), also for Winograd.
//!
//! `cargo run --release -p aligndrive-nn --example bench_conv -- --reps 5 --threads 2`
//!
//! Prints the median over `--reps` runs of each shape, GFLOP/s, the share of the fp32 peak (the
//! FMA peak measured in this run with all threads, and the nominal one given), the totals over
//! the trunk and FPN weighted by how often each shape occurs, and the load average at start and
//! end (the machine may be shared: read the ratios, not the absolute times, when it is loaded).
//! Not a test: nothing is asserted.

use std::time::Instant;

use aligndrive_nn::{
    Conv2d, ConvScratch, Precision, WeightSource, WinogradTile, parallel, relu_inplace,
};
use clap::Parser;

/// Command line.
#[derive(Parser, Debug)]
struct Args {
    /// Timed repetitions per shape and kernel (the median is reported).
    #[arg(long, default_value_t = 5)]
    reps: usize,
    /// Threads (size of the rayon pool the kernels run in).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Cameras per batch.
    #[arg(long, default_value_t = 6)]
    batch: usize,
    /// The fp32 peak to quote besides the measured one (GFLOP/s, all threads; the data
    /// sheet's, e.g. 358 for 2 Sapphire Rapids cores at 2.8 GHz); `-` columns without it.
    #[arg(long)]
    nominal_peak: Option<f64>,
    /// Only shapes whose name contains this (totals then cover those only).
    #[arg(long)]
    only: Option<String>,
}

/// One conv shape of the trunk or the FPN and how often it occurs.
struct Shape {
    name: &'static str,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    h: usize,
    w: usize,
    count: usize,
    /// The backbone adds a residual before the ReLU (a block's last conv).
    residual: bool,
    relu: bool,
    fpn: bool,
}

#[rustfmt::skip]
const SHAPES: &[Shape] = &[
    Shape { name: "stem 7x7/2 3->64", cin: 3, cout: 64, k: 7, stride: 2, h: 352, w: 640, count: 1, residual: false, relu: true, fpn: false },
    Shape { name: "L1 1x1 64->64", cin: 64, cout: 64, k: 1, stride: 1, h: 88, w: 160, count: 1, residual: false, relu: true, fpn: false },
    Shape { name: "L1 1x1 256->64", cin: 256, cout: 64, k: 1, stride: 1, h: 88, w: 160, count: 2, residual: false, relu: true, fpn: false },
    Shape { name: "L1 3x3 64->64", cin: 64, cout: 64, k: 3, stride: 1, h: 88, w: 160, count: 3, residual: false, relu: true, fpn: false },
    Shape { name: "L1 1x1 64->256 (+res)", cin: 64, cout: 256, k: 1, stride: 1, h: 88, w: 160, count: 4, residual: true, relu: true, fpn: false },
    Shape { name: "L2 1x1 256->128", cin: 256, cout: 128, k: 1, stride: 1, h: 88, w: 160, count: 1, residual: false, relu: true, fpn: false },
    Shape { name: "L2 3x3/2 128->128", cin: 128, cout: 128, k: 3, stride: 2, h: 88, w: 160, count: 1, residual: false, relu: true, fpn: false },
    Shape { name: "L2 1x1/2 256->512 ds", cin: 256, cout: 512, k: 1, stride: 2, h: 88, w: 160, count: 1, residual: false, relu: false, fpn: false },
    Shape { name: "L2 1x1 512->128", cin: 512, cout: 128, k: 1, stride: 1, h: 44, w: 80, count: 3, residual: false, relu: true, fpn: false },
    Shape { name: "L2 3x3 128->128", cin: 128, cout: 128, k: 3, stride: 1, h: 44, w: 80, count: 3, residual: false, relu: true, fpn: false },
    Shape { name: "L2 1x1 128->512 (+res)", cin: 128, cout: 512, k: 1, stride: 1, h: 44, w: 80, count: 4, residual: true, relu: true, fpn: false },
    Shape { name: "L3 1x1 512->256", cin: 512, cout: 256, k: 1, stride: 1, h: 44, w: 80, count: 1, residual: false, relu: true, fpn: false },
    Shape { name: "L3 3x3/2 256->256", cin: 256, cout: 256, k: 3, stride: 2, h: 44, w: 80, count: 1, residual: false, relu: true, fpn: false },
    Shape { name: "L3 1x1/2 512->1024 ds", cin: 512, cout: 1024, k: 1, stride: 2, h: 44, w: 80, count: 1, residual: false, relu: false, fpn: false },
    Shape { name: "L3 1x1 1024->256", cin: 1024, cout: 256, k: 1, stride: 1, h: 22, w: 40, count: 5, residual: false, relu: true, fpn: false },
    Shape { name: "L3 3x3 256->256", cin: 256, cout: 256, k: 3, stride: 1, h: 22, w: 40, count: 5, residual: false, relu: true, fpn: false },
    Shape { name: "L3 1x1 256->1024 (+res)", cin: 256, cout: 1024, k: 1, stride: 1, h: 22, w: 40, count: 6, residual: true, relu: true, fpn: false },
    Shape { name: "L4 1x1 1024->512", cin: 1024, cout: 512, k: 1, stride: 1, h: 22, w: 40, count: 1, residual: false, relu: true, fpn: false },
    Shape { name: "L4 3x3/2 512->512", cin: 512, cout: 512, k: 3, stride: 2, h: 22, w: 40, count: 1, residual: false, relu: true, fpn: false },
    Shape { name: "L4 1x1/2 1024->2048 ds", cin: 1024, cout: 2048, k: 1, stride: 2, h: 22, w: 40, count: 1, residual: false, relu: false, fpn: false },
    Shape { name: "L4 1x1 2048->512", cin: 2048, cout: 512, k: 1, stride: 1, h: 11, w: 20, count: 2, residual: false, relu: true, fpn: false },
    Shape { name: "L4 3x3 512->512", cin: 512, cout: 512, k: 3, stride: 1, h: 11, w: 20, count: 2, residual: false, relu: true, fpn: false },
    Shape { name: "L4 1x1 512->2048 (+res)", cin: 512, cout: 2048, k: 1, stride: 1, h: 11, w: 20, count: 3, residual: true, relu: true, fpn: false },
    Shape { name: "FPN lat 1x1 256->256", cin: 256, cout: 256, k: 1, stride: 1, h: 88, w: 160, count: 1, residual: false, relu: false, fpn: true },
    Shape { name: "FPN lat 1x1 512->256", cin: 512, cout: 256, k: 1, stride: 1, h: 44, w: 80, count: 1, residual: false, relu: false, fpn: true },
    Shape { name: "FPN lat 1x1 1024->256", cin: 1024, cout: 256, k: 1, stride: 1, h: 22, w: 40, count: 1, residual: false, relu: false, fpn: true },
    Shape { name: "FPN lat 1x1 2048->256", cin: 2048, cout: 256, k: 1, stride: 1, h: 11, w: 20, count: 1, residual: false, relu: false, fpn: true },
    Shape { name: "FPN out 3x3 256->256 @88x160", cin: 256, cout: 256, k: 3, stride: 1, h: 88, w: 160, count: 1, residual: false, relu: false, fpn: true },
    Shape { name: "FPN out 3x3 256->256 @44x80", cin: 256, cout: 256, k: 3, stride: 1, h: 44, w: 80, count: 1, residual: false, relu: false, fpn: true },
    Shape { name: "FPN out 3x3 256->256 @22x40", cin: 256, cout: 256, k: 3, stride: 1, h: 22, w: 40, count: 1, residual: false, relu: false, fpn: true },
    Shape { name: "FPN out 3x3 256->256 @11x20", cin: 256, cout: 256, k: 3, stride: 1, h: 11, w: 20, count: 1, residual: false, relu: false, fpn: true },
];

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unavailable".into())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Medians (ms) of each kernel, run in turn within every repetition so all see the same load.
fn time_all(reps: usize, kernels: &mut [&mut dyn FnMut()]) -> Vec<f64> {
    // warm-up: grows scratch, the pool's per-thread buffers
    kernels.iter_mut().for_each(|f| f());
    let mut ms = vec![Vec::new(); kernels.len()];
    for _ in 0..reps.max(1) {
        for (f, m) in kernels.iter_mut().zip(&mut ms) {
            let t = Instant::now();
            f();
            m.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    ms.into_iter().map(median).collect()
}

fn main() {
    let args = Args::parse();
    if let Err(e) = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.max(1))
        .build_global()
    {
        eprintln!("warning: rayon pool: {e}");
    }
    let load_start = loadavg();
    let threads = parallel::num_threads();
    let probe = aligndrive_nn::peak::fma_peak_gflops(threads, 20_000_000);
    let (peak, unit) = probe.map_or((f64::NAN, "no vector FMA"), |p| (p.gflops, p.unit));
    let nominal = |gfs: f64| {
        args.nominal_peak
            .map_or("-".into(), |n| format!("{:.0}%", 100.0 * gfs / n))
    };
    println!(
        "bench_conv: batch {} x 3 x 352 x 640, {threads} thread(s), {} reps (median), load average at start {load_start}",
        args.batch, args.reps
    );
    println!(
        "fp32 peak: {peak:.0} GFLOP/s measured now ({unit}, {threads} threads, under the current load), nominal {}",
        args.nominal_peak
            .map_or("not given".into(), |n| format!("{n:.0} GFLOP/s"))
    );
    let mut table = aligndrive_table::TextTable::plain([
        "shape", "x", "old ms", "new ms", "direct", "old/new", "new GF/s", "%meas", "%nom",
        "bf16 ms", "new/bf16", "F4 ms", "F4 err",
    ])
    .right_from(1);
    let src = WeightSource::generator(1);
    let n = args.batch;
    let (mut tot_old, mut tot_new, mut fl_trunk, mut fl_fpn) = ([0.0f64; 2], [0.0f64; 2], 0.0, 0.0);
    let mut tot_bf16 = [0.0f64; 2];
    let mut cs = ConvScratch::default();
    let mut worst = 0.0f32;
    for (i, s) in SHAPES.iter().enumerate() {
        if args
            .only
            .as_ref()
            .is_some_and(|f| !s.name.contains(f.as_str()))
        {
            continue;
        }
        let conv = Conv2d::load(
            &src.root().pp(i),
            s.cin,
            s.cout,
            s.k,
            s.stride,
            s.k / 2,
            s.fpn,
        );
        let (oh, ow) = conv.out_hw(s.h, s.w);
        let (il, ol) = (s.cin * s.h * s.w, s.cout * oh * ow);
        let x: Vec<f32> = (0..n * il)
            .map(|j| ((j * 7919) % 1000) as f32 / 1000.0 - 0.5)
            .collect();
        let res: Vec<f32> = (0..n * ol)
            .map(|j| ((j * 104_729) % 1000) as f32 / 1000.0 - 0.5)
            .collect();
        let mut out_old = vec![0.0f32; n * ol];
        let mut out_new = vec![0.0f32; n * ol];
        let mut cs_new = ConvScratch::default();
        let residual = s.residual.then_some(&res[..]);
        let direct = conv.clone().with_winograd(false);
        let wino = s.k == 3 && s.stride == 1;
        let mut out_direct = vec![0.0f32; if wino { n * ol } else { 0 }];
        let mut cs_direct = ConvScratch::default();
        let f4 = conv.clone().with_winograd_tile(WinogradTile::F4);
        let mut out_f4 = vec![0.0f32; if wino { n * ol } else { 0 }];
        let mut cs_f4 = ConvScratch::default();
        let bf16 = conv.clone().with_precision(Precision::Bf16);
        let bf16_on = bf16.precision() == Precision::Bf16;
        let mut out_bf16 = vec![0.0f32; n * ol];
        let mut cs_bf16 = ConvScratch::default();
        let mut old_k = || {
            for c in 0..n {
                let o = &mut out_old[c * ol..(c + 1) * ol];
                conv.forward_portable(&x[c * il..(c + 1) * il], s.h, s.w, o, &mut cs);
                if s.residual {
                    o.iter_mut()
                        .zip(&res[c * ol..(c + 1) * ol])
                        .for_each(|(o, r)| *o += r);
                }
                if s.relu {
                    relu_inplace(o);
                }
            }
        };
        let mut new_k = || {
            conv.forward_fused(&x, n, s.h, s.w, &mut out_new, residual, s.relu, &mut cs_new);
        };
        let mut direct_k = || {
            direct.forward_fused(
                &x,
                n,
                s.h,
                s.w,
                &mut out_direct,
                residual,
                s.relu,
                &mut cs_direct,
            );
        };
        let mut bf16_k = || {
            bf16.forward_fused(
                &x,
                n,
                s.h,
                s.w,
                &mut out_bf16,
                residual,
                s.relu,
                &mut cs_bf16,
            );
        };
        let mut f4_k = || {
            f4.forward_fused(&x, n, s.h, s.w, &mut out_f4, residual, s.relu, &mut cs_f4);
        };
        let mut kernels: Vec<&mut dyn FnMut()> = vec![&mut old_k, &mut new_k];
        if bf16_on {
            kernels.push(&mut bf16_k);
        }
        if wino {
            kernels.push(&mut direct_k);
            kernels.push(&mut f4_k);
        }
        let t = time_all(args.reps, &mut kernels);
        let (old, new) = (t[0], t[1]);
        let bf16_t = bf16_on.then(|| t[2]);
        let direct_col = wino
            .then(|| t[t.len() - 2])
            .map_or(String::from("-"), |d| format!("{d:.1}"));
        let f4_col = wino
            .then(|| t[t.len() - 1])
            .map_or(String::from("-"), |d| format!("{d:.1}"));
        // F(4x4)'s error relative to the direct sum's largest value (the bound its docs quote)
        let scale = out_old
            .iter()
            .fold(0.0f32, |m, v| m.max(v.abs()))
            .max(1e-30);
        let f4_err = out_f4
            .iter()
            .zip(&out_old)
            .map(|(a, b)| (a - b).abs() / scale)
            .fold(0.0f32, f32::max);
        let f4_err_col = if wino {
            format!("{f4_err:.1e}")
        } else {
            "-".into()
        };
        let (bf16_col, bf16_ratio) = bf16_t.map_or(("-".into(), "-".into()), |b| {
            (format!("{b:.1}"), format!("{:.2}x", new / b))
        });
        let maxdiff = out_old
            .iter()
            .zip(&out_new)
            .map(|(a, b)| (a - b).abs() / a.abs().max(1.0))
            .fold(0.0f32, f32::max);
        worst = worst.max(maxdiff);
        let gflop = 2.0 * (n * ol * s.cin * s.k * s.k) as f64 / 1e9;
        let gfs = gflop / (new / 1e3);
        table.row([
            s.name.to_string(),
            s.count.to_string(),
            format!("{old:.1}"),
            format!("{new:.1}"),
            direct_col,
            format!("{:.2}x", old / new),
            format!("{gfs:.1}"),
            format!("{:.0}%", 100.0 * gfs / peak),
            nominal(gfs),
            bf16_col,
            bf16_ratio,
            f4_col,
            f4_err_col,
        ]);
        let part = usize::from(s.fpn);
        tot_bf16[part] += bf16_t.unwrap_or(f64::NAN) * s.count as f64;
        tot_old[part] += old * s.count as f64;
        tot_new[part] += new * s.count as f64;
        if s.fpn {
            fl_fpn += gflop * s.count as f64;
        } else {
            fl_trunk += gflop * s.count as f64;
        }
    }
    print!("{table}");
    for (label, part, fl) in [("trunk convs", 0, fl_trunk), ("FPN convs", 1, fl_fpn)] {
        let gfs = fl / (tot_new[part] / 1e3);
        println!(
            "{label:<30} total {fl:.0} GFLOP: old {:.0} ms, new {:.0} ms, old/new {:.2}x, new {gfs:.0} GFLOP/s = {:.0}% of measured peak, {} of nominal",
            tot_old[part],
            tot_new[part],
            tot_old[part] / tot_new[part],
            100.0 * gfs / peak,
            nominal(gfs)
        );
    }
    for (label, part) in [("trunk convs", 0), ("FPN convs", 1)] {
        println!(
            "{label:<30} bf16 {:.0} ms, new/bf16 {:.2}x",
            tot_bf16[part],
            tot_new[part] / tot_bf16[part]
        );
    }
    let (o, nw) = (tot_old[0] + tot_old[1], tot_new[0] + tot_new[1]);
    println!(
        "trunk + FPN convs: old {o:.0} ms, new {nw:.0} ms, old/new {:.2}x; largest old-vs-new difference {worst:.1e} (relative to max(1,|old|), Winograd included); load average at end {}",
        o / nw,
        loadavg()
    );
}
