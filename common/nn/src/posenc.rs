//! Sinusoidal positional encodings, bit-for-bit in the order of the Python originals.
//!
//! Checked against SparseDrive `models/attention.py::gen_sineembed_for_position` and HiP-AD
//! `models/utils.py::{pos2posemb1d, nerf_positional_encoding}`. Arithmetic follows torch's order
//! (`x·2π` first, then `/dim_t`) in f32.

use std::f32::consts::PI;

/// `temperature^(2·⌊i/2⌋/n)` for `i in 0..n`, in f32 (torch `dim_t`).
fn dim_t(i: usize, n: usize, temperature: f32) -> f32 {
    temperature.powf((2 * (i / 2)) as f32 / n as f32)
}

/// Writes the interleaved `[sin x'_0, cos x'_1, sin x'_2, …]` of `v·2π / dim_t` into `out`.
fn interleaved(v: f32, n: usize, temperature: f32, out: &mut [f32]) {
    let scaled = v * (2.0 * PI);
    for (i, o) in out[..n].iter_mut().enumerate() {
        let a = scaled / dim_t(i, n, temperature);
        *o = if i % 2 == 0 { a.sin() } else { a.cos() };
    }
}

/// Official `models/attention.py get_1d_sincos_pos_embed_from_grid(embed_dim, arange(n))`:
/// row `m` of the `[n, embed_dim]` table is `[sin(m·ω_0..ω_{D/2}), cos(m·ω_0..ω_{D/2})]` with
/// `ω_i = 1/10000^(i/(D/2))`, computed in f64 as numpy does, then rounded to f32 (the official
/// module copies the numpy table into an f32 tensor). Used for the frozen tables the
/// checkpoint holds (generator values) and for the non-persistent buffers that it does not.
///
/// # Panics
/// If `embed_dim` is odd or `out` is shorter than `n × embed_dim`.
pub fn sincos_1d_table(embed_dim: usize, n: usize, out: &mut [f32]) {
    assert!(
        embed_dim.is_multiple_of(2),
        "sincos table: embed_dim must be even"
    );
    assert!(out.len() >= n * embed_dim, "sincos table: out too short");
    let half = embed_dim / 2;
    for (m, row) in out.chunks_exact_mut(embed_dim).take(n).enumerate() {
        for i in 0..half {
            let omega = 1.0 / 10000f64.powf(i as f64 / half as f64);
            let a = m as f64 * omega;
            row[i] = a.sin() as f32;
            row[half + i] = a.cos() as f32;
        }
    }
}

/// [`sincos_1d_table`] into a new `[n, embed_dim]` vector (for the frozen tables the heads
/// request through `Init::Values` at load: the drive path's `temporal_posi_embedding` and the
/// fusion's `position_embd`, the longitudinal head's tables).
///
/// # Panics
/// If `embed_dim` is odd.
pub fn sincos_1d_table_vec(embed_dim: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0.0; n * embed_dim];
    sincos_1d_table(embed_dim, n, &mut out);
    out
}

/// SparseDrive `gen_sineembed_for_position(pos, hidden_dim)`: for each of `n` points (rows of
/// `stride ≥ 2` values, x at 0 and y at 1, raw metres) writes `hidden_dim` values
/// `cat(pos_y, pos_x)`, each half `h = hidden_dim/2` long with `dim_t[i] = 10000^(2⌊i/2⌋/h)`,
/// `x' = 2π·x/dim_t`, `sin` at even `i`, `cos` at odd `i`. Allocates nothing.
///
/// # Panics
/// If `hidden_dim` is odd, `stride < 2`, or buffers are short.
pub fn gen_sineembed_for_position(
    pos: &[f32],
    n: usize,
    stride: usize,
    hidden_dim: usize,
    out: &mut [f32],
) {
    assert!(
        hidden_dim.is_multiple_of(2) && stride >= 2,
        "sineembed: hidden_dim even, stride >= 2"
    );
    assert!(
        pos.len() >= n.saturating_sub(1) * stride + 2 * usize::from(n > 0),
        "sineembed: pos too short"
    );
    assert!(
        out.len() >= n * hidden_dim,
        "sineembed: out shorter than {n}x{hidden_dim}"
    );
    let h = hidden_dim / 2;
    for i in 0..n {
        let (x, y) = (pos[i * stride], pos[i * stride + 1]);
        let row = &mut out[i * hidden_dim..(i + 1) * hidden_dim];
        let (ry, rx) = row.split_at_mut(h);
        interleaved(y, h, 10000.0, ry);
        interleaved(x, h, 10000.0, rx);
    }
}

/// HiP-AD `pos2posemb1d(pos, num_pos_feats, temperature=10000)`: for each scalar `pos[i]`
/// writes `num_pos_feats` values: `out[2k] = sin(x'_{2k})`, `out[2k+1] = cos(x'_{2k+1})`, with
/// `x'_j = pos·2π / 10000^(2⌊j/2⌋/num_pos_feats)` (note: the divisor is the full width).
/// Allocates nothing.
///
/// # Panics
/// If `num_pos_feats` is odd or `out` is shorter than `pos.len() × num_pos_feats`.
pub fn pos2posemb1d(pos: &[f32], num_pos_feats: usize, out: &mut [f32]) {
    assert!(
        num_pos_feats.is_multiple_of(2),
        "pos2posemb1d: num_pos_feats must be even"
    );
    assert!(
        out.len() >= pos.len() * num_pos_feats,
        "pos2posemb1d: out too short"
    );
    for (p, row) in pos.iter().zip(out.chunks_exact_mut(num_pos_feats)) {
        interleaved(*p, num_pos_feats, 10000.0, row);
    }
}

/// HiP-AD `nerf_positional_encoding(x, num_encoding_functions=l, include_input=False)` on `n`
/// rows of `d` values: output rows of `d·2·l` values laid out as
/// `[sin(f₀x) (d), cos(f₀x) (d), sin(f₁x) (d), cos(f₁x) (d), …]` with `f_k = 2^k` (no π).
/// The spec uses `l = 6`. Allocates nothing.
///
/// # Panics
/// If buffers are short.
pub fn nerf_positional_encoding(x: &[f32], n: usize, d: usize, l: usize, out: &mut [f32]) {
    let w = d * 2 * l;
    assert!(
        x.len() >= n * d && out.len() >= n * w,
        "nerf: buffers too short"
    );
    for i in 0..n {
        let xi = &x[i * d..(i + 1) * d];
        let row = &mut out[i * w..(i + 1) * w];
        for k in 0..l {
            let f = (k as f32).exp2();
            for (j, &v) in xi.iter().enumerate() {
                let a = v * f;
                row[2 * k * d + j] = a.sin();
                row[(2 * k + 1) * d + j] = a.cos();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sincos_table_matches_the_official_formula() {
        let t = sincos_1d_table_vec(8, 50);
        assert_eq!(t.len(), 50 * 8);
        // row 0: sin 0 = 0, cos 0 = 1
        assert_eq!(&t[..8], &[0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]);
        // row 3, i = 1: omega = 10000^(-1/4) = 0.1
        assert!((t[3 * 8 + 1] - (0.3f64).sin() as f32).abs() < 1e-7);
        assert!((t[3 * 8 + 5] - (0.3f64).cos() as f32).abs() < 1e-7);
    }

    #[test]
    fn sincos_table_layout() {
        let mut t = vec![0.0; 3 * 4];
        sincos_1d_table(4, 3, &mut t);
        // D/2 = 2: omega = [1, 1/100]; row m = [sin m, sin m/100, cos m, cos m/100]
        let want = [
            0.0,
            0.0,
            1.0,
            1.0,
            1f64.sin() as f32,
            0.01f64.sin() as f32,
            1f64.cos() as f32,
            0.01f64.cos() as f32,
        ];
        assert_eq!(&t[..8], &want);
        assert_eq!(t[8], 2f64.sin() as f32);
    }

    #[test]
    fn sineembed_layout() {
        let mut out = vec![0.0; 8];
        gen_sineembed_for_position(&[0.25, 0.5], 1, 2, 8, &mut out);
        // half = 4: dim_t = [1, 1, 100, 100]; y first.
        let y = 0.5 * 2.0 * PI;
        let x = 0.25 * 2.0 * PI;
        let want = [
            y.sin(),
            y.cos(),
            (y / 100.0).sin(),
            (y / 100.0).cos(),
            x.sin(),
            x.cos(),
            (x / 100.0).sin(),
            (x / 100.0).cos(),
        ];
        for (a, b) in out.iter().zip(want) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    #[test]
    fn posemb1d_layout() {
        let mut out = vec![0.0; 4];
        pos2posemb1d(&[1.0], 4, &mut out);
        // dim_t = [1, 1, 10000^(2/4)=100, 100]
        let a = 2.0 * PI;
        let want = [a.sin(), a.cos(), (a / 100.0).sin(), (a / 100.0).cos()];
        for (o, w) in out.iter().zip(want) {
            assert!((o - w).abs() < 1e-6);
        }
        let mut zero = vec![0.0; 4];
        pos2posemb1d(&[0.0], 4, &mut zero);
        assert_eq!(zero, [0.0, 1.0, 0.0, 1.0]);
    }

    #[test]
    fn nerf_layout() {
        let mut out = vec![0.0; 2 * 2 * 6];
        nerf_positional_encoding(&[0.5, -1.0], 1, 2, 6, &mut out);
        assert_eq!(out.len(), 24);
        for k in 0..6 {
            let f = 2f32.powi(k as i32);
            assert!((out[4 * k] - (0.5 * f).sin()).abs() < 1e-6);
            assert!((out[4 * k + 1] - (-f).sin()).abs() < 1e-6);
            assert!((out[4 * k + 2] - (0.5 * f).cos()).abs() < 1e-6);
            assert!((out[4 * k + 3] - (-f).cos()).abs() < 1e-6);
        }
    }
}
