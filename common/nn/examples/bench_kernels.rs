//! Rough timings of the hot kernels at AlignDrive sizes (`cargo run -p aligndrive-nn --example
//! bench_kernels`). Not a test: numbers depend on the machine.

use std::time::Instant;

use aligndrive_nn::*;

fn time(label: &str, iters: usize, mut f: impl FnMut()) {
    f(); // warm-up (grows scratch buffers)
    let t = Instant::now();
    for _ in 0..iters {
        f();
    }
    let ms = t.elapsed().as_secs_f64() * 1e3 / iters as f64;
    eprintln!("{label:<48} {ms:9.3} ms");
}

/// Rough timings of the hot kernels at AlignDrive sizes (no options besides `--help`).
#[derive(Debug, clap::Parser)]
struct Args {}

fn main() {
    let _: Args = clap::Parser::parse();
    let src = WeightSource::generator(0);
    let vb = src.root();
    let fill = |n: usize| -> Vec<f32> {
        (0..n)
            .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
            .collect()
    };

    let lin = Linear::load(&vb.pp("lin"), 512, 256, true);
    let x = fill(1481 * 512);
    let mut y = vec![0.0; 1481 * 256];
    time("linear 1481x512 -> 256", 20, || {
        lin.forward(&x, 1481, &mut y)
    });
    // The planning heads' products (480 longitudinal rows, 900 perception queries).
    for &(m, k, n) in &[
        (480, 256, 1024),
        (480, 1024, 256),
        (480, 256, 256),
        (900, 256, 1024),
    ] {
        let lin = Linear::load(&vb.pp(format!("head_{k}_{n}")), k, n, true);
        let x = fill(m * k);
        let mut y = vec![0.0; m * n];
        time(&format!("linear {m}x{k} -> {n}"), 50, || {
            lin.forward(&x, m, &mut y)
        });
    }

    let stem = Conv2d::load_with_bn(&vb.pp("conv1"), &vb.pp("bn1"), 3, 64, 7, 2, 3, false);
    let img = fill(3 * 352 * 640);
    let mut o = vec![0.0; 64 * 176 * 320];
    let mut cs = ConvScratch::default();
    time("conv 7x7 s2 3->64 @352x640", 3, || {
        stem.forward(&img, 352, 640, &mut o, &mut cs);
    });
    let c3 = Conv2d::load(&vb.pp("c3"), 64, 64, 3, 1, 1, false);
    let f = fill(64 * 88 * 160);
    let mut o3 = vec![0.0; 64 * 88 * 160];
    time("conv 3x3 s1 64->64 @88x160", 5, || {
        c3.forward(&f, 88, 160, &mut o3, &mut cs);
    });
    let c1 = Conv2d::load(&vb.pp("c1"), 256, 64, 1, 1, 0, false);
    let f1 = fill(256 * 88 * 160);
    time("conv 1x1 256->64 @88x160", 5, || {
        c1.forward(&f1, 88, 160, &mut o3, &mut cs);
    });

    let hw = [(88, 160), (44, 80), (22, 40), (11, 20)];
    let geo = FeatureGeometry::new(6, 256, &hw);
    let mut data = vec![0.0; geo.len()];
    let levels: Vec<Vec<f32>> = hw.iter().map(|&(h, w)| fill(6 * 256 * h * w)).collect();
    // What a channels-first producer would pay (the FPN writes channels-last directly).
    time(
        "CHW -> channels-last transpose (6 cams, 4 levels, C=256)",
        5,
        || {
            for (l, (m, &(h, w))) in levels.iter().zip(&hw).enumerate() {
                for cam in 0..6 {
                    geo.write_chw(&mut data, cam, l, &m[cam * 256 * h * w..]);
                }
            }
        },
    );
    let fm = geo.view(&data).expect("sized by the geometry");
    let (n, p, g) = (900, 13, 8);
    let uv: Vec<f32> = fill(n * 6 * p * 2).iter().map(|v| v + 0.5).collect();
    let w = vec![1.0 / (6.0 * 4.0 * 13.0); n * 6 * 4 * p * g];
    let mut out = vec![0.0; n * 256];
    time("DFA 900 x 6cam x 4lvl x 13pts, G=8", 5, || {
        deformable_aggregation(&fm, &uv, &w, n, p, g, &mut out)
    });

    let mha = MultiheadAttention::load(&vb.pp("attn"), 256, 8);
    let q = fill(480 * 16 * 256);
    let mut ao = vec![0.0; q.len()];
    let mut sc = AttnScratch::default();
    time("MHA batched 480 x 16 tokens, E=256, causal", 5, || {
        mha.forward_batched(480, 16, 16, &q, &q, &q, AttnMask::Causal, &mut ao, &mut sc)
    });
    let q9 = fill(900 * 512);
    let mut o9 = vec![0.0; q9.len()];
    let mha512 = MultiheadAttention::load(&vb.pp("attn512"), 512, 8);
    time("MHA 900 x 900, E=512", 5, || {
        mha512.forward(&q9, &q9, &q9, 900, 900, AttnMask::None, &mut o9, &mut sc)
    });
}
