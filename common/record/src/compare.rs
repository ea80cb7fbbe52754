//! Comparing a replayed output with the recorded one, tensor by tensor: the largest absolute
//! and relative error over the whole replay, and exact equality for flags and indices.

use aligndrive_contracts::TensorLayout;

/// Tensors that hold flags, indices, classes or codes: compared exactly.
pub const EXACT: [&str; 19] = [
    "mode",
    "candidate",
    "reference_candidate",
    "current_collision",
    "red_light_boost",
    "soft_retry",
    "fallback",
    "is_stuck",
    "rule_hard",
    "rule_soft",
    "rule_used",
    "first_collision_hard",
    "first_collision_soft",
    "collides",
    "long.agent_index",
    "long.agent_class",
    "long.light_state",
    "nav.command",
    "law_step",
];

/// When two values count as equal: `|a − b| ≤ abs + rel·|recorded|` (numpy's `allclose`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerance {
    /// Absolute part.
    pub abs: f32,
    /// Relative part.
    pub rel: f32,
}

impl Default for Tolerance {
    fn default() -> Self {
        Self {
            abs: 1e-5,
            rel: 1e-4,
        }
    }
}

/// The differences of one tensor over every compared frame.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorDiff {
    /// Tensor name.
    pub name: String,
    /// Compared exactly.
    pub exact: bool,
    /// Largest |replayed − recorded|.
    pub max_abs: f32,
    /// Largest |replayed − recorded| / |recorded| (recorded values of 0 left out).
    pub max_rel: f32,
    /// Elements beyond the tolerance (or different, for an exact tensor).
    pub failures: u64,
    /// Frame of the first failure.
    pub first_failed_frame: Option<u64>,
    /// Elements compared.
    pub elements: u64,
}

/// The running comparison of one replay.
#[derive(Debug, Clone)]
pub struct Comparison {
    /// Per tensor (or field), in layout order.
    pub tensors: Vec<TensorDiff>,
    /// The tolerance applied.
    pub tolerance: Tolerance,
    /// Frames compared.
    pub frames: u64,
    /// Differences beyond the tensors (a stage that fails in one run only), by frame.
    pub events: Vec<(u64, String)>,
}

impl Comparison {
    /// A comparison of the tensors of `names` (flags and indices by [`EXACT`]).
    pub fn new<'a>(names: impl IntoIterator<Item = &'a str>, tolerance: Tolerance) -> Self {
        Self {
            tensors: names
                .into_iter()
                .map(|n| TensorDiff {
                    name: n.to_string(),
                    exact: EXACT.contains(&n),
                    max_abs: 0.0,
                    max_rel: 0.0,
                    failures: 0,
                    first_failed_frame: None,
                    elements: 0,
                })
                .collect(),
            tolerance,
            frames: 0,
            events: Vec::new(),
        }
    }

    /// A comparison of every tensor of `layout`.
    pub fn for_layout(layout: &TensorLayout, tolerance: Tolerance) -> Self {
        Self::new(layout.specs().iter().map(|s| s.name), tolerance)
    }

    /// Adds one value pair of tensor `k` (a NaN on one side only is a failure; NaN on both
    /// sides is equal).
    pub fn add(&mut self, k: usize, frame: u64, recorded: f32, replayed: f32) {
        let tol = self.tolerance;
        let t = &mut self.tensors[k];
        t.elements += 1;
        let both_nan = recorded.is_nan() && replayed.is_nan();
        let d = if both_nan {
            0.0
        } else {
            (replayed - recorded).abs()
        };
        let d = if d.is_nan() { f32::INFINITY } else { d };
        t.max_abs = t.max_abs.max(d);
        if recorded != 0.0 && d.is_finite() {
            t.max_rel = t.max_rel.max(d / recorded.abs());
        }
        let bad = if t.exact {
            !(both_nan || replayed == recorded)
        } else {
            d > tol.abs + tol.rel * recorded.abs()
        };
        if bad {
            t.failures += 1;
            t.first_failed_frame.get_or_insert(frame);
        }
    }

    /// Compares one frame's payloads of `layout`.
    pub fn add_payload(
        &mut self,
        layout: &TensorLayout,
        frame: u64,
        recorded: &[f32],
        replayed: &[f32],
    ) {
        for (k, s) in layout.specs().iter().enumerate() {
            if s.dtype != aligndrive_contracts::Dtype::F32 {
                continue;
            }
            let r = recorded.get(s.offset..s.offset + s.len).unwrap_or(&[]);
            let p = replayed.get(s.offset..s.offset + s.len).unwrap_or(&[]);
            for (a, b) in r.iter().zip(p) {
                self.add(k, frame, *a, *b);
            }
        }
        self.frames += 1;
    }

    /// True when every tensor is within its tolerance.
    pub fn passed(&self) -> bool {
        self.events.is_empty() && self.tensors.iter().all(|t| t.failures == 0)
    }
}

impl std::fmt::Display for Comparison {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut table = aligndrive_table::TextTable::plain([
            "tensor", "compare", "max abs", "max rel", "elements", "failed", "result",
        ])
        .right_from(1);
        table.set_align(6, aligndrive_table::Align::Left);
        for t in &self.tensors {
            if t.elements == 0 {
                continue;
            }
            let result = match t.first_failed_frame {
                None => "ok".to_string(),
                Some(fr) => format!("DIFFERS (first at frame {fr})"),
            };
            table.row([
                t.name.to_string(),
                if t.exact { "exact" } else { "tol" }.to_owned(),
                format!("{:.3e}", t.max_abs),
                format!("{:.3e}", t.max_rel),
                t.elements.to_string(),
                t.failures.to_string(),
                result,
            ]);
        }
        write!(f, "{table}")?;
        for (frame, what) in &self.events {
            writeln!(f, "frame {frame}: DIFFERS: {what}")?;
        }
        write!(
            f,
            "{} frames compared, tolerance abs {:e} + rel {:e}: {}",
            self.frames,
            self.tolerance.abs,
            self.tolerance.rel,
            if self.passed() {
                "identical within tolerance"
            } else {
                "DIFFERENT"
            }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floats_use_the_tolerance_flags_are_exact() {
        let mut c = Comparison::new(["long.scores", "mode"], Tolerance::default());
        c.add(0, 1, 1.0, 1.0 + 5e-5);
        c.add(1, 1, 2.0, 2.0);
        assert!(c.passed());
        assert!((c.tensors[0].max_rel - 5e-5).abs() < 1e-6);
        c.add(0, 2, 1.0, 1.01);
        assert!(!c.passed());
        assert_eq!(c.tensors[0].first_failed_frame, Some(2));
        let mut e = Comparison::new(
            ["mode"],
            Tolerance {
                abs: 10.0,
                rel: 10.0,
            },
        );
        e.add(0, 3, 2.0, 3.0);
        assert_eq!(
            e.tensors[0].failures, 1,
            "an index differs whatever the tolerance"
        );
        let mut n = Comparison::new(["x"], Tolerance::default());
        n.add(0, 0, f32::NAN, f32::NAN);
        assert!(n.passed());
        n.add(0, 1, 1.0, f32::NAN);
        assert!(!n.passed());
    }
}
