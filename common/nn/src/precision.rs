//! Arithmetic precision of the convolutions: fp32 (the default and the reference) or bf16
//! inputs with fp32 accumulation, and which bf16 kernel this CPU runs.
//!
//! bf16 keeps fp32's 8-bit exponent and rounds the mantissa to 8 bits (7 stored), so a product
//! of two bf16 values is exact in fp32 and only the inputs' rounding (≤ 2⁻⁹ relative each)
//! separates a bf16 convolution from the fp32 one. Weights are rounded once at load, the
//! activations per call (round to nearest, ties to even, as PyTorch's `.to(torch.bfloat16)`).
//!
//! Kernels ([`Bf16Kernel`], detected at run time, the first that applies):
//! - **AMX** (`tdpbf16ps` on the tile unit; CPUID `amx-tile` + `amx-bf16` and, on Linux, the
//!   process's permission for the tile state, requested once with
//!   `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`): 16 output channels × 48 positions
//!   per step as three 16×16 fp32 tiles, 16 × 16 × 32 multiply-adds per instruction. A refused
//!   permission (an old kernel, a seccomp filter) is logged and the next kernel runs.
//! - **AVX512-BF16** (`vdpbf16ps`, x86-64 with `avx512bf16` + `avx512bw`): the packed GEMM of
//!   [`crate::conv_gemm`] with its panels holding bf16 pairs; 32 multiply-adds per instruction
//!   where fp32 FMA does 16 (on the Sapphire Rapids class CPUs measured, one such instruction
//!   per cycle against two FMAs: no faster than fp32, see docs/parity-and-benchmarks.md).
//! - **Portable** (aarch64 and every other non-x86 target): im2col of the bf16-rounded
//!   activations times the bf16-rounded weights on the fp32 GEMM ([`crate::matmul`]: the
//!   portable one there), accumulating in fp32. It is also the twin the AVX512-BF16 kernel is
//!   tested against (on faer, on x86).
//! - x86-64 **without** AVX512-BF16: bf16 is refused with a warning and the convolutions stay
//!   fp32 (emulating bf16 there would only lose accuracy, at no gain in speed).
//!

use std::sync::OnceLock;

/// Arithmetic precision of a layer.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Precision {
    /// fp32 inputs and accumulation: the reference.
    #[default]
    Fp32,
    /// bf16 inputs (weights rounded at load, activations per call), fp32 accumulation.
    Bf16,
}

/// The bf16 kernel a CPU runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bf16Kernel {
    /// `tdpbf16ps` on AMX tiles (x86-64 Linux with AMX-BF16 and the tile-state permission).
    Amx,
    /// `vdpbf16ps` on AVX-512 (x86-64 with `avx512bf16` and `avx512bw`).
    Avx512Bf16,
    /// bf16-rounded inputs on the fp32 im2col + GEMM path (non-x86 targets).
    Portable,
}

/// Whether this CPU runs the AVX512-BF16 kernel (also what the AMX kernel's packing needs).
pub(crate) fn avx512_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the AMX kernel may run: CPUID reports AMX-TILE and AMX-BF16 and the kernel granted
/// this process the tile state (asked once; the answer is kept).
pub(crate) fn amx() -> bool {
    static GRANTED: OnceLock<bool> = OnceLock::new();
    *GRANTED.get_or_init(|| avx512_bf16() && amx_cpuid() && amx_permission())
}

/// CPUID.(EAX=7, ECX=0):EDX bit 24 (AMX-TILE) and bit 22 (AMX-BF16).
fn amx_cpuid() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: CPUID leaf 7 exists on every CPU with AVX-512 (checked by the caller first).
        let edx = std::arch::x86_64::__cpuid_count(7, 0).edx;
        edx & (1 << 24) != 0 && edx & (1 << 22) != 0
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Asks Linux for the AMX tile data state (`arch_prctl(ARCH_REQ_XCOMP_PERM, 18)`); a refusal
/// is logged with its errno. Other systems: no AMX.
fn amx_permission() -> bool {
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    {
        const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
        const XFEATURE_XTILEDATA: libc::c_long = 18;
        // SAFETY: a plain system call with integer arguments; it only changes which XSAVE
        // states this process may use.
        let r = unsafe {
            libc::syscall(
                libc::SYS_arch_prctl,
                ARCH_REQ_XCOMP_PERM,
                XFEATURE_XTILEDATA,
            )
        };
        if r != 0 {
            tracing::warn!(
                error = %std::io::Error::last_os_error(),
                "the CPU has AMX but Linux refused the tile state                  (arch_prctl ARCH_REQ_XCOMP_PERM): bf16 runs on AVX512-BF16 instead"
            );
        }
        r == 0
    }
    #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
    {
        false
    }
}

/// The bf16 kernel of this CPU, or `None` (x86-64 without AVX512-BF16: bf16 falls back to fp32).
pub fn bf16_kernel() -> Option<Bf16Kernel> {
    #[cfg(target_arch = "x86_64")]
    {
        if amx() {
            Some(Bf16Kernel::Amx)
        } else {
            avx512_bf16().then_some(Bf16Kernel::Avx512Bf16)
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        Some(Bf16Kernel::Portable)
    }
}

/// The precision a model built for `requested` runs at on this CPU: `Bf16` where a bf16 kernel
/// exists, else `Fp32` with a warning (logged once per process) that names the missing CPU
/// feature and the config key.
pub fn resolve(requested: Precision) -> Precision {
    match (requested, bf16_kernel()) {
        (Precision::Fp32, _) => Precision::Fp32,
        (Precision::Bf16, Some(kernel)) => {
            static NOTED: OnceLock<()> = OnceLock::new();
            NOTED.get_or_init(|| tracing::info!(?kernel, "bf16 convolutions and large linears"));
            Precision::Bf16
        }
        (Precision::Bf16, None) => {
            static WARNED: OnceLock<()> = OnceLock::new();
            WARNED.get_or_init(|| {
                tracing::warn!(
                    "model.precision = \"bf16\" needs AVX512-BF16 (avx512bf16 + avx512bw) on \
                     x86-64, which this CPU lacks: running fp32 instead (set model.precision = \
                     \"fp32\" to silence this)"
                )
            });
            Precision::Fp32
        }
    }
}

/// `v` rounded to the nearest bf16 (ties to even), as fp32; NaN stays NaN, ±inf stays.
pub fn round_bf16(v: f32) -> f32 {
    half::bf16::from_f32(v).to_f32()
}

/// The bf16 bit pattern of `v` (nearest, ties to even).
pub(crate) fn bf16_bits(v: f32) -> u16 {
    half::bf16::from_f32(v).to_bits()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_is_nearest_even_and_keeps_specials() {
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties go to the even mantissa (1).
        assert_eq!(round_bf16(1.0 + 2f32.powi(-8)), 1.0);
        // 1 + 3·2^-8 is halfway between 1 + 2^-7 and 1 + 2^-6: ties to even (1 + 2^-6).
        assert_eq!(round_bf16(1.0 + 3.0 * 2f32.powi(-8)), 1.0 + 2f32.powi(-6));
        assert_eq!(
            round_bf16(1.0 + 2f32.powi(-8) + 2f32.powi(-12)),
            1.0 + 2f32.powi(-7)
        );
        assert!(round_bf16(f32::NAN).is_nan());
        assert_eq!(round_bf16(f32::NEG_INFINITY), f32::NEG_INFINITY);
        assert_eq!(bf16_bits(-2.0), 0xC000);
        let x = 0.123_456_79f32;
        assert!((round_bf16(x) - x).abs() <= x * 2f32.powi(-9));
    }

    #[test]
    fn fp32_always_resolves_to_fp32_and_bf16_follows_the_cpu() {
        assert_eq!(resolve(Precision::Fp32), Precision::Fp32);
        let expect = if bf16_kernel().is_some() {
            Precision::Bf16
        } else {
            Precision::Fp32
        };
        assert_eq!(resolve(Precision::Bf16), expect);
    }
}
