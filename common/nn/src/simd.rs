//! Run-time dispatch of plain-Rust elementwise kernels to an AVX-512 build of themselves.
//!
//! The workspace compiles for the baseline x86-64 target (SSE2), where LLVM vectorizes a
//! branch-free loop four lanes wide. [`avx512_twin!`] wraps such a loop body in a second copy
//! compiled with `avx512f` enabled (sixteen lanes, and LLVM's `vzeroupper` on return) and picks
//! it when the CPU has AVX-512F; elsewhere (and off x86_64) the baseline body runs. Both copies
//! are the same source, so they compute the same values up to the vector width LLVM picks for
//! reassociation-free code (bit-identical for the kernels here: no reductions are reordered).

/// Defines `$vis fn $name(args) -> ret` that calls `$body(args)`, compiled for AVX-512F when
/// the CPU has it (detected at run time). `$body` should be `#[inline(always)]` so that its
/// loop is compiled inside each copy.
macro_rules! avx512_twin {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? = $body:path;) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn wide($($arg: $ty),*) $(-> $ret)? {
                    $body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: AVX-512F was detected at run time.
                    return unsafe { wide($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}

pub(crate) use avx512_twin;
