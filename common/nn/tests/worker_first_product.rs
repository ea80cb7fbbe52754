//! A pool worker's first product allocates nothing: faer's sequential kernel allocates its
//! packing memory on a thread's first product, so a worker that joins its first product only
//! after a process's warm-up frames (it was parked, or late, during them) would allocate in a
//! steady-state frame. The worker runs one product when it starts
//! (`matmul::warm_up_thread`). Its own binary: the check needs a fresh pool.

use aligndrive_nn::{matmul_xwt, parallel};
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
        // Split by columns into six tasks: the worker claims some of them.
        let (m, k, n) = (96, 256, 1024);
        let x: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 - 3.0).collect();
        let w: Vec<f32> = (0..n * k).map(|i| (i % 5) as f32 - 2.0).collect();
        let mut y = vec![0.0; m * n];
        // The caller's own first product (below the split threshold: on this thread only).
        matmul_xwt(&mut y, &x, &w, 8, k, 8, false);
        let before = alloc_count::allocations();
        for _ in 0..100 {
            matmul_xwt(&mut y, &x, &w, m, k, n, false);
        }
        let made = alloc_count::allocations() - before;
        assert_eq!(
            made, 0,
            "split products after the pool's start made {made} allocations"
        );
    });
}
