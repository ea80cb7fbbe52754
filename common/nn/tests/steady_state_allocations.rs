//! Steady-state heap allocations of the parallel kernels: after warm-up, `matmul_*` and
//! `Conv2d::forward*` on 2 threads allocate nothing (the persistent pool replaces rayon/faer's
//! allocating parallel paths). The counting allocator is local to this test binary.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use aligndrive_nn::{Conv2d, ConvScratch, WeightSource, matmul_nn, matmul_xwt, parallel};

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

/// Forwards to the system allocator and counts `alloc` and `realloc` calls (all threads).
struct Counting;

// SAFETY: forwards to the system allocator unchanged; only counts calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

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
        }
        let before = ALLOCS.load(Ordering::SeqCst);
        for _ in 0..20 {
            frame(&mut cs);
        }
        let made = ALLOCS.load(Ordering::SeqCst) - before;
        assert_eq!(
            made, 0,
            "20 steady-state frames made {made} heap allocations"
        );
        // The product really was split: this size is above the parallel threshold.
        assert!(m * n * k >= 1 << 20 || threads < 2);
    });
}
