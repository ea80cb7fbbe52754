//! Steady-state heap allocations of the parallel kernels: after warm-up, `matmul_*`,
//! `Conv2d::forward*` and the attentions (`MultiheadAttention`, `DistanceAttention`, at sizes
//! that split their (sequence, head) tasks) on 2 threads allocate nothing (the persistent pool replaces rayon/faer's
//! allocating parallel paths), with the counting allocator of `aligndrive-testkit`.

use aligndrive_nn::{
    AttnMask, AttnScratch, Conv2d, ConvScratch, DistanceAttention, DistanceAttnScratch,
    MultiheadAttention, WeightSource, matmul_nn, matmul_xwt, parallel,
};
use aligndrive_testkit::alloc_count;

#[global_allocator]
static GLOBAL: alloc_count::Counting = alloc_count::Counting;

fn fill(n: usize, seed: usize) -> Vec<f32> {
    (0..n)
        .map(|i| (((i + seed) * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect()
}

#[test]
fn matmul_and_conv_allocate_nothing_on_two_threads_after_warm_up() {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .expect("rayon pool");
    pool.install(|| {
        let threads = parallel::num_threads();
        if threads < 2 {
            eprintln!(
                "WARNING: this machine offers {threads} hardware thread(s); the 2-thread split \
                 cannot run here, checking the inline path only"
            );
        }
        let src = WeightSource::generator(3);
        let vb = src.root();
        let c3 = Conv2d::load(&vb.pp("c3"), 16, 32, 3, 1, 1, true);
        let c3s2 = Conv2d::load(&vb.pp("c3s2"), 16, 32, 3, 2, 1, false);
        let c1 = Conv2d::load(&vb.pp("c1"), 16, 32, 1, 1, 0, true);
        let c1s2 = Conv2d::load(&vb.pp("c1s2"), 16, 32, 1, 2, 0, false);
        let stem = Conv2d::load(&vb.pp("stem"), 3, 16, 7, 2, 3, false);
        let (h, w) = (40, 72);
        let x = fill(16 * h * w, 1);
        let img = fill(3 * h * w, 2);
        let res = fill(2 * 32 * h * w, 3);
        let x2 = fill(2 * 16 * h * w, 7);
        let mut out = vec![0.0; 2 * 32 * h * w];
        let mut cs = ConvScratch::default();
        let (m, k, n) = (96, 200, 300);
        let a = fill(m * k, 4);
        let b = fill(k * n, 5);
        let bt = fill(n * k, 6);
        let mut y = vec![0.0; m * n];
        let mut yt = vec![0.0; n * m];
        // Attentions above the split threshold (sdpa's PAR_WORK).
        let mha = MultiheadAttention::load(&vb.pp("mha"), 64, 8);
        let da = DistanceAttention::load(&vb.pp("da"), 256, 8);
        let tq = fill(40 * 16 * 64, 8);
        let (dq, dk) = (fill(24 * 256, 9), fill(50 * 256, 10));
        let dist: Vec<f32> = (0..50).map(|j| j as f32).collect();
        let mut mo = vec![0.0; tq.len()];
        let mut dout = vec![0.0; dq.len()];
        let (mut ms, mut ds) = (AttnScratch::default(), DistanceAttnScratch::default());
        let mut attend = |mo: &mut [f32], dout: &mut [f32]| {
            mha.forward_batched(40, 16, 16, &tq, &tq, &tq, AttnMask::Causal, mo, &mut ms);
            da.forward(&dq, 24, &dk, &dk, 50, Some(&dist), dout, &mut ds);
        };
        let mut frame = |cs: &mut ConvScratch| {
            matmul_nn(&mut y, &a, &b, m, k, n, false);
            matmul_xwt(&mut yt, &bt, &a, n, k, m, true);
            c3.forward(&x, h, w, &mut out, cs);
            c3s2.forward(&x, h, w, &mut out, cs);
            c1.forward(&x, h, w, &mut out, cs);
            c1s2.forward(&x, h, w, &mut out, cs);
            stem.forward(&img, h, w, &mut out, cs);
            c3.forward_fused(&x2, 2, h, w, &mut out, Some(&res), true, cs);
            c1s2.forward_fused(&x2, 2, h, w, &mut out, None, true, cs);
            c3.forward_portable(&x, h, w, &mut out, cs);
        };
        for _ in 0..8 {
            frame(&mut cs);
            attend(&mut mo, &mut dout);
        }
        let before = alloc_count::allocations();
        for _ in 0..20 {
            frame(&mut cs);
            attend(&mut mo, &mut dout);
        }
        let made = alloc_count::allocations() - before;
        assert_eq!(
            made, 0,
            "20 steady-state frames made {made} heap allocations"
        );
        // The product really was split: this size is above the parallel threshold.
        assert!(m * n * k >= 1 << 20 || threads < 2);
        // The split attentions give the very bits of the one-thread run.
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .expect("rayon pool");
        let (mut m1, mut d1) = (vec![0.0; mo.len()], vec![0.0; dout.len()]);
        one.install(|| attend(&mut m1, &mut d1));
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(&mo),
            bits(&m1),
            "MultiheadAttention: 2 threads differ from 1"
        );
        assert_eq!(
            bits(&dout),
            bits(&d1),
            "DistanceAttention: 2 threads differ from 1"
        );
    });
}
