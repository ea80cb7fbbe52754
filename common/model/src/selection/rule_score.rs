//! The time-based rule score of a candidate from its first colliding step (official
//! `socre_collision` in `score_module/compute_b2d_score_wyh.py`).

/// Score of a candidate whose first colliding step (0-based, over the `steps` future steps) is
/// `first`, `None` when it never collides: 0 when `first < steps/2`, otherwise
/// `round2((first − (steps/2 − 0.1)) / (steps/2))`, 1 without collision. Computed in f32 with
/// half-to-even rounding like `torch.round`. At 15 steps: 7 → 0.01, 8 → 0.16, 9 → 0.3,
/// 10 → 0.44, 11 → 0.59, 12 → 0.73, 13 → 0.87, 14 → 1.01 (a collision at the last step scores
/// above a clean candidate: an official quirk, kept).
pub fn time_score(first: Option<usize>, steps: usize) -> f32 {
    let half = steps / 2;
    match first {
        None => 1.0,
        Some(k) if k < half => 0.0,
        Some(k) => {
            let offset = (half as f64 - 0.1) as f32;
            let s = (k as f32 - offset) / half as f32;
            (s * 100.0).round_ties_even() / 100.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_official_table_at_15_steps() {
        let want = [
            (None, 1.0),
            (Some(0), 0.0),
            (Some(6), 0.0),
            (Some(7), 0.01),
            (Some(8), 0.16),
            (Some(9), 0.3),
            (Some(10), 0.44),
            (Some(11), 0.59),
            (Some(12), 0.73),
            (Some(13), 0.87),
            (Some(14), 1.01),
        ];
        for (k, s) in want {
            assert!(
                (time_score(k, 15) - s).abs() < 1e-6,
                "{k:?}: {}",
                time_score(k, 15)
            );
        }
        // 0.6 threshold: a first collision at step 12 (2.6 s) or later passes.
        assert!(time_score(Some(11), 15) < 0.6 && time_score(Some(12), 15) >= 0.6);
    }
}
