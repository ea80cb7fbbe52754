//! The fp32 multiply-add peak of this machine, measured: what the benchmarks' "% of peak"
//! columns divide by.
//!
//! Each thread runs 12 independent chains of vector FMAs held in registers (no memory
//! traffic) on the widest unit the packed convolution uses here ([`crate::conv_gemm`]'s kernel:
//! 16-lane AVX-512 or 8-lane AVX2 FMA); 12 chains cover the FMA latency times the FMA ports of
//! the cores measured (4 cycles × 2 ports on Zen 3, 4 × 2 on Sapphire Rapids). The result is
//! what the cores deliver now, at their current clock and under the current load: a measured
//! ceiling, not the data sheet's.

#[cfg(target_arch = "x86_64")]
use std::time::Instant;

/// Chains per thread.
#[cfg(target_arch = "x86_64")]
const CHAINS: usize = 12;

/// The vector FMA unit [`fma_peak_gflops`] measured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Peak {
    /// GFLOP/s of all threads together (2 FLOP per lane per FMA).
    pub gflops: f64,
    /// The unit, e.g. "AVX-512 FMA" or "AVX2 FMA".
    pub unit: &'static str,
}

/// Measures the fp32 FMA peak of `threads` threads running at once for about `iters` · 12
/// vector FMAs each, or None where this CPU has no vector FMA the kernels use (off x86-64, or
/// without AVX2 + FMA).
#[cfg(target_arch = "x86_64")]
pub fn fma_peak_gflops(threads: usize, iters: usize) -> Option<Peak> {
    let kernel = crate::conv_gemm::kernel()?;
    let unit = match kernel {
        crate::conv_gemm::Kernel::Avx512 => "AVX-512 FMA",
        crate::conv_gemm::Kernel::Avx2Fma => "AVX2 FMA",
    };
    let gflops = std::thread::scope(|s| {
        let hs: Vec<_> = (0..threads.max(1))
            .map(|_| s.spawn(move || one_thread(kernel, iters.max(1))))
            .collect();
        hs.into_iter()
            .map(|h| h.join().unwrap_or(f64::NAN))
            .sum::<f64>()
    });
    Some(Peak { gflops, unit })
}

/// Measures the fp32 FMA peak: None off x86-64 (no kernel of [`crate::conv_gemm`] runs there).
#[cfg(not(target_arch = "x86_64"))]
pub fn fma_peak_gflops(_threads: usize, _iters: usize) -> Option<Peak> {
    None
}

/// One thread's GFLOP/s on `kernel`'s unit.
#[cfg(target_arch = "x86_64")]
fn one_thread(kernel: crate::conv_gemm::Kernel, iters: usize) -> f64 {
    let t = Instant::now();
    let (sum, lanes) = match kernel {
        // SAFETY: the kernel's features were detected ([`crate::conv_gemm::kernel`]).
        crate::conv_gemm::Kernel::Avx512 => (unsafe { chains_avx512(iters) }, 16),
        // SAFETY: as above.
        crate::conv_gemm::Kernel::Avx2Fma => (unsafe { chains_avx2(iters) }, 8),
    };
    let dt = t.elapsed().as_secs_f64();
    std::hint::black_box(sum);
    (iters * CHAINS * lanes * 2) as f64 / dt / 1e9
}

/// `iters` rounds of 12 independent 16-lane FMA chains.
///
/// # Safety
/// AVX-512F must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn chains_avx512(iters: usize) -> f32 {
    use std::arch::x86_64::*;
    let (a, b) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
    let mut acc = [_mm512_set1_ps(1.0); CHAINS];
    for _ in 0..iters {
        for x in acc.iter_mut() {
            *x = _mm512_fmadd_ps(*x, a, b);
        }
    }
    _mm512_reduce_add_ps(
        acc.iter()
            .fold(_mm512_setzero_ps(), |s, &x| _mm512_add_ps(s, x)),
    )
}

/// `iters` rounds of 12 independent 8-lane FMA chains.
///
/// # Safety
/// AVX2 and FMA must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn chains_avx2(iters: usize) -> f32 {
    use std::arch::x86_64::*;
    let (a, b) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    let mut acc = [_mm256_set1_ps(1.0); CHAINS];
    for _ in 0..iters {
        for x in acc.iter_mut() {
            *x = _mm256_fmadd_ps(*x, a, b);
        }
    }
    let s = acc
        .iter()
        .fold(_mm256_setzero_ps(), |s, &x| _mm256_add_ps(s, x));
    let mut lanes = [0.0f32; 8];
    // SAFETY: `lanes` holds 8 floats.
    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), s) };
    lanes.iter().sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_peak_is_positive_and_finite_where_a_kernel_runs() {
        match fma_peak_gflops(1, 10_000) {
            Some(p) => assert!(p.gflops.is_finite() && p.gflops > 0.0, "{p:?}"),
            None => assert!(!crate::conv_gemm::available()),
        }
    }
}
