//! The selection's output tensors: names, shapes and offsets in the plan topic
//! ([`SelectionLayout`]), the views the selection writes in place ([`SelectionOutputs`]), the
//! typed scalars ([`SelectionSummary`]) and an owned buffer for tests and tools
//! ([`SelectionBuffers`]). Every tensor is f32; indices and flags are exact integers (flags
//! 0/1, `fastest_threshold` −1 when none).

use super::{Fallback, SelectionDims, SelectionError};

pub use crate::layout::TensorEntry;

/// The scalar tensors, in layout order (each of shape `[1]`).
pub const SCALARS: [&str; 9] = [
    "mode",
    "candidate",
    "reference_candidate",
    "fastest_threshold",
    "current_collision",
    "red_light_boost",
    "soft_retry",
    "fallback",
    "is_stuck",
];

/// Names, shapes and offsets of the selection's tensors, in order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SelectionLayout {
    entries: Vec<TensorEntry>,
    len: usize,
}

impl SelectionLayout {
    /// The layout for `dims`.
    pub fn new(dims: SelectionDims) -> Self {
        let (c, t) = (dims.candidates, dims.steps);
        let mut shapes: Vec<(&'static str, Vec<usize>)> =
            SCALARS.iter().map(|&n| (n, vec![1])).collect();
        shapes.extend([
            ("waypoints", vec![t, 2]),
            ("fastest_waypoints", vec![t, 2]),
            ("reference_scores", vec![c]),
            ("rule_hard", vec![c]),
            ("rule_soft", vec![c]),
            ("rule_used", vec![c]),
            ("first_collision_hard", vec![c]),
            ("first_collision_soft", vec![c]),
            ("collides", vec![c]),
            ("overlap", vec![c, t + 1]),
            ("min_gap", vec![c, t + 1]),
        ]);
        let (entries, len) = crate::layout::pack(shapes);
        Self { entries, len }
    }

    /// Floats of the whole block.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the block is empty (never, for valid sizes).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The tensors in order.
    pub fn entries(&self) -> &[TensorEntry] {
        &self.entries
    }

    /// Carves `buf` (exactly [`SelectionLayout::len`] floats, e.g. the plan sample's selection
    /// block) into the views the selection writes.
    pub fn split<'a>(&self, buf: &'a mut [f32]) -> Result<SelectionOutputs<'a>, SelectionError> {
        if buf.len() != self.len {
            return Err(SelectionError::Shape {
                name: "selection output block",
                expected: self.len,
                got: buf.len(),
                shape: format!("{} floats of the selection layout", self.len),
            });
        }
        Ok(self.carve(buf))
    }

    /// Carves a buffer of exactly `self.len` floats (checked by the callers).
    fn carve<'a>(&self, buf: &'a mut [f32]) -> SelectionOutputs<'a> {
        let mut rest = buf;
        let mut it = self.entries.iter();
        let mut take = || {
            let len = it.next().map_or(0, |e| e.len);
            let (head, tail) = std::mem::take(&mut rest).split_at_mut(len);
            rest = tail;
            head
        };
        // Scalars: one float each (layout order = SCALARS).
        let mut scalar = || &mut take()[0];
        let mode = scalar();
        let candidate = scalar();
        let reference_candidate = scalar();
        let fastest_threshold = scalar();
        let current_collision = scalar();
        let red_light_boost = scalar();
        let soft_retry = scalar();
        let fallback = scalar();
        let is_stuck = scalar();
        SelectionOutputs {
            mode,
            candidate,
            reference_candidate,
            fastest_threshold,
            current_collision,
            red_light_boost,
            soft_retry,
            fallback,
            is_stuck,
            waypoints: take(),
            fastest_waypoints: take(),
            reference_scores: take(),
            rule_hard: take(),
            rule_soft: take(),
            rule_used: take(),
            first_collision_hard: take(),
            first_collision_soft: take(),
            collides: take(),
            overlap: take(),
            min_gap: take(),
        }
    }
}

/// The selection's outputs as views (written in place by [`super::Selector::select`]).
#[derive(Debug)]
pub struct SelectionOutputs<'a> {
    /// Selected drive-path mode.
    pub mode: &'a mut f32,
    /// Selected candidate of that mode (official `winner_grand_rule`).
    pub candidate: &'a mut f32,
    /// First argmax of the raw longitudinal logits of the mode (official `winner_grand`).
    pub reference_candidate: &'a mut f32,
    /// Highest candidate index with rule score above the threshold, −1 when none.
    pub fastest_threshold: &'a mut f32,
    /// The ego rectangle at t = 0 overlaps an agent.
    pub current_collision: &'a mut f32,
    /// The red-light boost was applied.
    pub red_light_boost: &'a mut f32,
    /// No candidate passed with the first scores; redone with the soft scores.
    pub soft_retry: &'a mut f32,
    /// [`Fallback::code`] of the final pass.
    pub fallback: &'a mut f32,
    /// The `is_stuck` input this frame used.
    pub is_stuck: &'a mut f32,
    /// Final waypoints at 5 Hz, absolute, `[steps, 2]` (t = 0.2 … 3.0 s).
    pub waypoints: &'a mut [f32],
    /// Waypoints of `fastest_threshold`, absolute `[steps, 2]` (not re-projected; zeros when
    /// there is none).
    pub fastest_waypoints: &'a mut [f32],
    /// Reference scores after the red-light boost, `[candidates]`.
    pub reference_scores: &'a mut [f32],
    /// Hard rule scores `[candidates]`.
    pub rule_hard: &'a mut [f32],
    /// Soft rule scores `[candidates]`.
    pub rule_soft: &'a mut [f32],
    /// The rule scores the choice used (official `rule_scores`): soft when stuck or retried.
    pub rule_used: &'a mut [f32],
    /// First colliding future step per candidate (hard), `steps` when none.
    pub first_collision_hard: &'a mut [f32],
    /// The same for the soft gap.
    pub first_collision_soft: &'a mut [f32],
    /// Per candidate: collides within the horizon under the scores used.
    pub collides: &'a mut [f32],
    /// SAT overlap with any agent per candidate and step, `[candidates, steps + 1]`.
    pub overlap: &'a mut [f32],
    /// Smallest clamped gap to any agent per candidate and step, `[candidates, steps + 1]`
    /// (100 m where no proper agent rectangle exists, the official sentinel).
    pub min_gap: &'a mut [f32],
}

/// The scalar results, typed (returned by [`super::Selector::select`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SelectionSummary {
    /// Selected drive-path mode.
    pub mode: usize,
    /// Selected candidate.
    pub candidate: usize,
    /// First argmax of the raw longitudinal logits.
    pub reference_candidate: usize,
    /// Highest candidate with rule score above the threshold.
    pub fastest_threshold: Option<usize>,
    /// Ego overlaps an agent at t = 0.
    pub current_collision: bool,
    /// Red-light boost applied.
    pub red_light_boost: bool,
    /// Soft retry taken.
    pub soft_retry: bool,
    /// Fallback of the final pass.
    pub fallback: Fallback,
}

/// An owned selection block with its layout (tests, tools, a process without a loaned sample).
#[derive(Debug, Clone)]
pub struct SelectionBuffers {
    layout: SelectionLayout,
    buf: Vec<f32>,
}

impl SelectionBuffers {
    /// Zeroed buffers for `dims`.
    pub fn new(dims: SelectionDims) -> Self {
        let layout = SelectionLayout::new(dims);
        let buf = vec![0.0; layout.len()];
        Self { layout, buf }
    }

    /// The views to write.
    pub fn outputs(&mut self) -> SelectionOutputs<'_> {
        self.layout.carve(&mut self.buf)
    }

    /// The tensor `name` (a layout name), if any.
    pub fn get(&self, name: &str) -> Option<&[f32]> {
        self.layout
            .entries()
            .iter()
            .find(|e| e.name == name)
            .map(|e| &self.buf[e.offset..e.offset + e.len])
    }

    /// The layout.
    pub fn layout(&self) -> &SelectionLayout {
        &self.layout
    }
}
