//! Run-time dispatch of plain-Rust elementwise kernels to wider builds of themselves.
//!
//! The workspace compiles for the baseline x86-64 target (SSE2), where LLVM vectorizes a
//! branch-free loop four lanes wide. [`wide_twin!`] wraps such a loop body in two more copies,
//! one compiled with `avx512f` enabled (sixteen lanes) and one with `avx2` + `fma` (eight lanes,
//! for CPUs without AVX-512), each with LLVM's `vzeroupper` on return, and picks the widest the
//! CPU has; elsewhere (and off x86_64) the baseline body runs. All copies are the same source,
//! so they compute the same values up to the vector width LLVM picks for reassociation-free
//! code (bit-identical for the kernels here: no reductions are reordered, and Rust never
//! contracts a multiply and an add into an FMA on its own).

/// Defines `$vis fn $name(args) -> ret` that calls `$body(args)`, compiled for AVX-512F or for
/// AVX2 + FMA when the CPU has them (detected at run time). `$body` should be `#[inline(always)]` so that its
/// loop is compiled inside each copy.
macro_rules! wide_twin {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? = $body:path;) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn wide($($arg: $ty),*) $(-> $ret)? {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn eight($($arg: $ty),*) $(-> $ret)? {
                    $body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: AVX-512F was detected at run time.
                    return unsafe { wide($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: AVX2 and FMA were detected at run time.
                    return unsafe { eight($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}

pub(crate) use wide_twin;
