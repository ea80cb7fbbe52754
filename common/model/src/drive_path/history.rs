//! The plan-query history: official `InstanceBankPlan` (`models/instance_bank.py`) as the SOTA
//! config drives it (`num_temp_instances = 24 = num_anchor`, `queue_length = 50`,
//! `temporal_gap = 0` → 1, `force_check_timeinterval = True`).
//!
//! - `cache` keeps **all** Q final plan queries (feature and per-step anchor) of every frame in a
//!   FIFO of H frames; the confidence bookkeeping of the official `cache` never reaches an
//!   output and is not reproduced.
//! - `get` at the start of the next frame: before the first frame (and after a reset) the FIFO
//!   holds H zero entries; `Δt = t − t_cached` (f32) and, when `|Δt| > max_time_interval`, every
//!   entry is zeroed **in place** (features and anchors; the official mask is per batch row and
//!   the batch is 1). The history fed to `temp_gnn` is `feature + temporal_posi_embedding[j]`
//!   with `j = 0` the oldest entry, and the anchor embedding of each entry's anchor.
//!
//! The anchor embeddings are computed once per entry when it is cached (and as the embedding of
//! a zero anchor for zeroed entries) instead of re-encoding all H·Q anchors every frame as the
//! official `encode_anchor(temp_anchor)` does: the same rows through the same encoder.

use aligndrive_nn::Tensor;

use super::anchors::{AnchorEncScratch, AnchorEncoder};

/// Ring of the last H frames' plan queries.
#[derive(Debug)]
pub(crate) struct PlanHistory {
    h: usize,
    q: usize,
    c: usize,
    a: usize,
    /// `[H, Q, C]` cached features, slot order (oldest at `head`).
    feature: Vec<f32>,
    /// `[H, Q, 2S]` cached per-step anchors.
    anchor: Vec<f32>,
    /// `[H, Q, C]` anchor embeddings of `anchor`.
    embed: Vec<f32>,
    /// `[Q, C]` embedding of a zero anchor (what a zeroed entry encodes to).
    zero_embed: Vec<f32>,
    /// `temporal_posi_embedding [H, C]` (frozen sin-cos, loaded from the checkpoint).
    pe: Tensor,
    /// Slot of the oldest entry.
    head: usize,
    /// Timestamp of the last cached frame.
    last: Option<f64>,
    /// The entries as [`PlanHistory::save`] last copied them (preallocated).
    saved: Saved,
}

/// A copy of the history's entries, slot pointer and last timestamp.
#[derive(Debug)]
struct Saved {
    feature: Vec<f32>,
    anchor: Vec<f32>,
    embed: Vec<f32>,
    head: usize,
    last: Option<f64>,
}

impl PlanHistory {
    /// Empty history of `h` frames of `q` queries; `zero_embed` from the encoder.
    pub(crate) fn new(
        h: usize,
        q: usize,
        c: usize,
        anchor_dim: usize,
        pe: Tensor,
        enc: &AnchorEncoder,
        s: &mut AnchorEncScratch,
    ) -> Self {
        let mut zero_embed = vec![0.0; q * c];
        enc.forward(&vec![0.0; q * anchor_dim], q, &mut zero_embed, s);
        let mut me = Self {
            h,
            q,
            c,
            a: anchor_dim,
            feature: vec![0.0; h * q * c],
            anchor: vec![0.0; h * q * anchor_dim],
            embed: vec![0.0; h * q * c],
            zero_embed,
            pe,
            head: 0,
            last: None,
            saved: Saved {
                feature: vec![0.0; h * q * c],
                anchor: vec![0.0; h * q * anchor_dim],
                embed: vec![0.0; h * q * c],
                head: 0,
                last: None,
            },
        };
        me.clear();
        me
    }

    /// Every entry zero (features, anchors; embeddings of a zero anchor).
    fn clear(&mut self) {
        self.feature.fill(0.0);
        self.anchor.fill(0.0);
        for slot in self.embed.chunks_exact_mut(self.q * self.c) {
            slot.copy_from_slice(&self.zero_embed);
        }
        self.head = 0;
    }

    /// Copies the history aside (into preallocated buffers: no allocation), so that a frame
    /// that must not be learned from can run `begin_frame` and `push` and be undone by
    /// [`Self::restore`].
    pub(crate) fn save(&mut self) {
        let s = &mut self.saved;
        s.feature.copy_from_slice(&self.feature);
        s.anchor.copy_from_slice(&self.anchor);
        s.embed.copy_from_slice(&self.embed);
        (s.head, s.last) = (self.head, self.last);
    }

    /// Puts back what [`Self::save`] copied.
    pub(crate) fn restore(&mut self) {
        let s = &self.saved;
        self.feature.copy_from_slice(&s.feature);
        self.anchor.copy_from_slice(&s.anchor);
        self.embed.copy_from_slice(&s.embed);
        (self.head, self.last) = (s.head, s.last);
    }

    /// Forgets everything (as before the first frame).
    pub(crate) fn reset(&mut self) {
        self.clear();
        self.last = None;
    }

    /// The official `get` time check for a frame at `t`: returns `true` when the history was
    /// cleared (first frame, or `|Δt| > max_dt` with `force_check`).
    pub(crate) fn begin_frame(&mut self, t: f64, max_dt: f32, force_check: bool) -> bool {
        match self.last {
            None => {
                self.clear();
                true
            }
            Some(prev) => {
                let dt = (t - prev) as f32;
                let keep = dt.abs() <= max_dt;
                if !keep && force_check {
                    self.clear();
                    true
                } else {
                    false
                }
            }
        }
    }

    /// The `temp_gnn` inputs, query-major `[Q, H, C]`: `value = feature + PE[j]`,
    /// `key = value + anchor_embed` (official `key_pos = temp_anchor_embed`).
    pub(crate) fn keys_values(&self, key: &mut [f32], value: &mut [f32]) {
        let (h, q, c) = (self.h, self.q, self.c);
        for qi in 0..q {
            for j in 0..h {
                let slot = (self.head + j) % h;
                let src = (slot * q + qi) * c;
                let dst = (qi * h + j) * c;
                let pe = &self.pe.data[j * c..(j + 1) * c];
                for k in 0..c {
                    let v = self.feature[src + k] + pe[k];
                    value[dst + k] = v;
                    key[dst + k] = v + self.embed[src + k];
                }
            }
        }
    }

    /// The entries' anchor embeddings, query-major `[Q, H, C]` (for the parity trace).
    pub(crate) fn embeds_query_major(&self, out: &mut [f32]) {
        let (h, q, c) = (self.h, self.q, self.c);
        for qi in 0..q {
            for j in 0..h {
                let slot = (self.head + j) % h;
                out[(qi * h + j) * c..(qi * h + j + 1) * c]
                    .copy_from_slice(&self.embed[(slot * q + qi) * c..(slot * q + qi + 1) * c]);
            }
        }
    }

    /// The official `cache`: appends this frame's final `feature [Q, C]` and `anchor [Q, 2S]`
    /// as the newest entry, dropping the oldest. Allocates only while `s` grows.
    pub(crate) fn push(
        &mut self,
        t: f64,
        feature: &[f32],
        anchor: &[f32],
        enc: &AnchorEncoder,
        s: &mut AnchorEncScratch,
    ) {
        let (q, c, a) = (self.q, self.c, self.a);
        let slot = self.head;
        self.feature[slot * q * c..(slot + 1) * q * c].copy_from_slice(&feature[..q * c]);
        self.anchor[slot * q * a..(slot + 1) * q * a].copy_from_slice(&anchor[..q * a]);
        enc.forward(
            &self.anchor[slot * q * a..(slot + 1) * q * a],
            q,
            &mut self.embed[slot * q * c..(slot + 1) * q * c],
            s,
        );
        self.head = (self.head + 1) % self.h;
        self.last = Some(t);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aligndrive_nn::WeightSource;

    fn bank(h: usize) -> (PlanHistory, AnchorEncoder, AnchorEncScratch) {
        let vb = WeightSource::generator(9).root();
        let enc = AnchorEncoder::load(&vb, 8, 15, 6);
        let pe: Vec<f32> = (0..h * 8).map(|i| i as f32 * 0.01).collect();
        let mut s = AnchorEncScratch::default();
        let b = PlanHistory::new(h, 4, 8, 30, Tensor::new(&[h, 8], pe).unwrap(), &enc, &mut s);
        (b, enc, s)
    }

    #[test]
    fn fifo_order_oldest_first_and_wraps() {
        let (mut b, enc, mut s) = bank(3);
        assert!(b.begin_frame(0.0, 2.0, true));
        for f in 0..5 {
            let t = f as f64 * 0.1;
            if f > 0 {
                assert!(!b.begin_frame(t, 2.0, true));
            }
            let feat = vec![f as f32 + 1.0; 4 * 8];
            b.push(t, &feat, &vec![0.5; 4 * 30], &enc, &mut s);
        }
        // frames 2, 3, 4 remain (values 3, 4, 5), oldest first, plus the slot embedding
        let (mut k, mut v) = (vec![0.0; 4 * 3 * 8], vec![0.0; 4 * 3 * 8]);
        b.keys_values(&mut k, &mut v);
        for j in 0..3 {
            let pe = b.pe.data[j * 8];
            assert_eq!(v[j * 8], 3.0 + j as f32 + pe, "slot {j}");
        }
        assert_ne!(k[0], v[0], "keys carry the anchor embedding");
    }

    #[test]
    fn a_gap_longer_than_max_clears_only_when_forced() {
        let (mut b, enc, mut s) = bank(2);
        b.begin_frame(0.0, 2.0, true);
        b.push(0.0, &[1.0; 32], &[0.5; 120], &enc, &mut s);
        assert!(!b.begin_frame(2.0, 2.0, true), "exactly max is kept");
        assert!(
            !b.begin_frame(5.0, 2.0, false),
            "kept without the official check"
        );
        assert!(b.begin_frame(5.0, 2.0, true), "cleared with it");
        let (mut k, mut v) = (vec![0.0; 4 * 2 * 8], vec![0.0; 4 * 2 * 8]);
        b.keys_values(&mut k, &mut v);
        assert_eq!(v[0], b.pe.data[0], "zeroed feature + PE");
        assert_eq!(k[0] - v[0], b.zero_embed[0], "zeroed anchor's embedding");
        assert!(
            b.begin_frame(-1.0e9, 2.0, true),
            "time going far back clears too"
        );
    }
}
