//! The seeded, order-free weight generator: per-tensor RNG streams derived from the name.

use rand::RngExt;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::Init;

/// FNV-1a 64 over `bytes`.
fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// SplitMix64 step (used to expand the 64-bit hash into a 32-byte ChaCha seed).
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The RNG for one tensor: ChaCha8 seeded by `FNV-1a64(name) ^ seed`, expanded with SplitMix64.
/// Stable across machines, Rust versions and request order.
fn tensor_rng(seed: u64, name: &str) -> ChaCha8Rng {
    let mut s = fnv1a64(name.as_bytes()) ^ seed;
    let mut key = [0u8; 32];
    for chunk in key.chunks_exact_mut(8) {
        chunk.copy_from_slice(&splitmix64(&mut s).to_le_bytes());
    }
    ChaCha8Rng::from_seed(key)
}

pub(super) fn generate(seed: u64, name: &str, n: usize, init: &Init) -> Result<Vec<f32>, String> {
    let mut rng = tensor_rng(seed, name);
    Ok(match init {
        Init::KaimingNormal { fan_in } => {
            let std = (2.0 / (*fan_in).max(1) as f32).sqrt();
            (0..n)
                .map(|_| std * rng.sample::<f32, _>(StandardNormal))
                .collect()
        }
        Init::Uniform { bound } => (0..n)
            .map(|_| (2.0 * rng.random::<f32>() - 1.0) * bound)
            .collect(),
        Init::UniformRange { low, high } => (0..n)
            .map(|_| low + (high - low) * rng.random::<f32>())
            .collect(),
        Init::Constant(c) => vec![*c; n],
        Init::Normal { mean, std } => (0..n)
            .map(|_| mean + std * rng.sample::<f32, _>(StandardNormal))
            .collect(),
        Init::Values(v) => {
            if v.len() != n {
                return Err(format!(
                    "Init::Values has {} values, shape needs {n}",
                    v.len()
                ));
            }
            v.clone()
        }
    })
}
#[cfg(test)]
mod tests {
    use crate::weights::test_files::problems;
    use crate::weights::{Init, LoadProblem, Tensor, WeightSource};

    #[test]
    fn generator_is_deterministic_and_order_free() {
        let build = |seed: u64, reverse: bool| {
            let src = WeightSource::generator(seed);
            let vb = src.root().pp("layers").pp(3);
            let mut names = vec!["a", "b", "c"];
            if reverse {
                names.reverse();
            }
            for n in names {
                vb.get(&[4, 5], n, Init::KaimingNormal { fan_in: 5 });
            }
            src.resolved_tensors()
        };
        let a = build(1, false);
        assert_eq!(a, build(1, true));
        assert_ne!(a, build(2, false));
        assert_eq!(a[0].0, "layers.3.a");
        // values differ between tensors and look like the requested distribution
        assert_ne!(a[0].2, a[1].2);
        let src = WeightSource::generator(0);
        let t = src.root().get(&[10_000], "u", Init::Uniform { bound: 0.5 });
        assert!(t.as_slice().iter().all(|v| v.abs() <= 0.5));
        let m = t.as_slice().iter().sum::<f32>() / 10_000.0;
        assert!(m.abs() < 0.02);
        let bad = src.root().get(&[3], "v", Init::Values(vec![1.0]));
        assert_eq!(bad, Tensor::zeros(&[3]));
        assert!(matches!(
            &problems(src.finish(false).unwrap_err())[..],
            [LoadProblem::BadInit { .. }]
        ));
    }
}
