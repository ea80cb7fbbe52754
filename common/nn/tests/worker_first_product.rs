//! A pool worker's first product allocates nothing: faer's sequential kernel allocates its
//! packing memory on a thread's first product, and the AMX linear its bf16 row buffer on a
//! thread's first bf16 product, so a worker that joins its first product only after a
//! process's warm-up frames (it was parked, or late, during them) would allocate in a
//! steady-state frame. The worker prepares both when it starts (`matmul::warm_up_thread`).
//! Its own binary, one test: the check needs a fresh pool and no other test allocating.

use aligndrive_nn::{Linear, Precision, WeightSource, matmul_xwt, parallel};
use aligndrive_testkit::alloc_count;

#[global_allocator]
static GLOBAL: alloc_count::Counting = alloc_count::Counting;

#[test]
fn a_workers_first_product_allocates_nothing() {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .expect("rayon pool");
    pool.install(|| {
        if parallel::num_threads() < 2 {
            eprintln!("WARNING: one hardware thread here: no pool worker to check");
        }
        // Start the pool with tasks that run no product, and give the worker time to start.
        parallel::parallel_for(4, 2, &|_, _| {});
        std::thread::sleep(std::time::Duration::from_millis(50));
        // fp32, split by columns into six tasks: the worker claims some of them.
        let (m, k, n) = (96, 256, 1024);
        let x: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 - 3.0).collect();
        let w: Vec<f32> = (0..n * k).map(|i| (i % 5) as f32 - 2.0).collect();
        let mut y = vec![0.0; m * n];
        // The caller's own first products (below the split thresholds: on this thread only).
        matmul_xwt(&mut y, &x, &w, 8, k, 8, false);
        let src = WeightSource::generator(1);
        let lin = Linear::load(&src.root().pp("fc"), k, n, true).with_precision(Precision::Bf16);
        lin.forward(&x[..2 * k], 2, &mut y);
        let before = alloc_count::allocations();
        for _ in 0..100 {
            matmul_xwt(&mut y, &x, &w, m, k, n, false);
        }
        let made = alloc_count::allocations() - before;
        assert_eq!(
            made, 0,
            "fp32 products after the pool's start made {made} allocations"
        );
        // bf16 (on AMX where the CPU has it; else the portable path), split into row blocks x
        // column chunks.
        let before = alloc_count::allocations();
        for _ in 0..100 {
            lin.forward(&x, m, &mut y);
        }
        let made = alloc_count::allocations() - before;
        assert_eq!(
            made, 0,
            "bf16 products after the pool's start made {made} allocations"
        );
    });
}
