//! Steady-state heap allocations of the portable GEMM (`aligndrive_nn::gemm_portable`, the
//! sequential product on targets other than x86_64; tested on every target): a thread's first
//! product reserves its packing buffers for the largest blocks, later products of any size
//! allocate nothing, with the counting allocator of `aligndrive-testkit`.

use aligndrive_nn::gemm_portable::gemm;
use aligndrive_testkit::alloc_count;
use faer::{Accum, MatMut, MatRef};

#[global_allocator]
static GLOBAL: alloc_count::Counting = alloc_count::Counting;

fn fill(n: usize, seed: usize) -> Vec<f32> {
    (0..n)
        .map(|i| (((i + seed) * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect()
}

#[test]
fn portable_gemm_allocates_only_on_a_threads_first_product() {
    // Crossing every block (depth 600 > KC, rows 300 > MC, columns 2100 > NC), the Linear
    // layout (rhs = wᵀ), a column-major lhs, a strided dst, and a small product after them.
    let (m, k, n) = (300, 600, 2100);
    let a = fill(m * k, 1);
    let b = fill(k * n, 2);
    let w = fill(64 * k, 3);
    let mut c = vec![0.0f32; m * n];
    let mut ct = vec![0.0f32; 64 * (m + 3)];
    let mut small = vec![0.0f32; 9 * 5];
    let frame = |c: &mut [f32], ct: &mut [f32], small: &mut [f32]| {
        gemm(
            MatMut::from_row_major_slice_mut(c, m, n),
            Accum::Replace,
            MatRef::from_row_major_slice(&a, m, k),
            MatRef::from_row_major_slice(&b, k, n),
        );
        // ct [64, m] at row stride m + 3 (+)= w · aᵀ.
        let d = MatMut::from_column_major_slice_with_stride_mut(ct, m, 64, m + 3).transpose_mut();
        gemm(
            d,
            Accum::Add,
            MatRef::from_row_major_slice(&w, 64, k),
            MatRef::from_row_major_slice(&a, m, k).transpose(),
        );
        gemm(
            MatMut::from_row_major_slice_mut(small, 9, 5),
            Accum::Replace,
            MatRef::from_column_major_slice(&a[..9 * 7], 9, 7),
            MatRef::from_row_major_slice(&b[..7 * 5], 7, 5),
        );
    };
    std::thread::scope(|s| {
        s.spawn(|| {
            // A fresh thread: its first product packs into new buffers, which the counter sees.
            // The small product first: it reserves the buffers of the largest blocks.
            let mut tiny = [0.0f32; 4];
            let t0 = alloc_count::allocations();
            gemm(
                MatMut::from_row_major_slice_mut(&mut tiny, 2, 2),
                Accum::Replace,
                MatRef::from_row_major_slice(&a[..6], 2, 3),
                MatRef::from_row_major_slice(&b[..6], 3, 2),
            );
            let warm = alloc_count::allocations() - t0;
            assert!(warm > 0, "the first product allocated no packing buffer");
            let before = alloc_count::allocations();
            for _ in 0..6 {
                frame(&mut c, &mut ct, &mut small);
            }
            let made = alloc_count::allocations() - before;
            assert_eq!(
                made, 0,
                "6 rounds of portable products of every size made {made} heap allocations"
            );
        });
    });
    // The products computed something (the correctness is the unit tests').
    assert!(c.iter().any(|&v| v != 0.0) && small.iter().any(|&v| v != 0.0));
}
