//! The validity flag and its reason bits.

/// Validity of a message: valid when no reason bit is set. Bits of every input are OR-ed
/// into the output's reasons as [`Validity::INVALID_INPUT`] (openpilot's `valid` rule).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash)]
pub struct Validity(pub u32);

impl Validity {
    /// Valid: no reason set.
    pub const VALID: Validity = Validity(0);
    /// An input did not arrive (never, or not for this frame).
    pub const MISSING_INPUT: u32 = 1 << 0;
    /// An input missed its arrival deadline, or the stage exceeded its budget.
    pub const LATE: u32 = 1 << 1;
    /// An input is older (now − sensor time) than its maximum age.
    pub const STALE: u32 = 1 << 2;
    /// An input was itself marked invalid by its producer.
    pub const INVALID_INPUT: u32 = 1 << 3;
    /// A tensor holds NaN or infinity.
    pub const NON_FINITE: u32 = 1 << 4;
    /// The declared layout disagrees with the configuration.
    pub const BAD_SHAPE: u32 = 1 << 5;
    /// The producer of an input is dead.
    pub const PRODUCER_DEAD: u32 = 1 << 6;
    /// A fault was injected on purpose.
    pub const FAULT_INJECTED: u32 = 1 << 7;
    /// The stage's own computation failed.
    pub const STAGE_ERROR: u32 = 1 << 8;
    /// The schema version differs.
    pub const SCHEMA_MISMATCH: u32 = 1 << 9;
    /// A stamp lies in the future (the producer's clock runs ahead).
    pub const FUTURE_STAMP: u32 = 1 << 10;
    /// A finite value lies outside its plausible range (or an index outside its table).
    pub const OUT_OF_RANGE: u32 = 1 << 11;
    /// The frame was already seen (a duplicate, or a frozen producer resending it).
    pub const REPEATED_FRAME: u32 = 1 << 12;

    /// The producer is shutting down (control's final stop command).
    pub const SHUTDOWN: u32 = 1 << 13;

    /// The producer did not compute this payload (an input was missing, malformed, non-finite
    /// or itself not computed, or the computation failed): it holds another frame's values.
    /// A consumer never computes on it and marks its own output so.
    pub const NOT_COMPUTED: u32 = 1 << 14;

    /// The sample comes from another pipeline: its configuration hash or weights hash
    /// ([`crate::PipelineId`]) differs from the consumer's.
    pub const FOREIGN_PIPELINE: u32 = 1 << 15;

    /// Every reason bit with its name, for reports.
    pub const NAMES: [(u32, &'static str); 16] = [
        (Self::MISSING_INPUT, "missing_input"),
        (Self::LATE, "late"),
        (Self::STALE, "stale"),
        (Self::INVALID_INPUT, "invalid_input"),
        (Self::NON_FINITE, "non_finite"),
        (Self::BAD_SHAPE, "bad_shape"),
        (Self::PRODUCER_DEAD, "producer_dead"),
        (Self::FAULT_INJECTED, "fault_injected"),
        (Self::STAGE_ERROR, "stage_error"),
        (Self::SCHEMA_MISMATCH, "schema_mismatch"),
        (Self::FUTURE_STAMP, "future_stamp"),
        (Self::OUT_OF_RANGE, "out_of_range"),
        (Self::REPEATED_FRAME, "repeated_frame"),
        (Self::SHUTDOWN, "shutdown"),
        (Self::NOT_COMPUTED, "not_computed"),
        (Self::FOREIGN_PIPELINE, "foreign_pipeline"),
    ];

    /// True when no reason is set.
    pub const fn is_valid(self) -> bool {
        self.0 == 0
    }

    /// Adds reason bits.
    pub fn set(&mut self, bits: u32) {
        self.0 |= bits;
    }

    /// True when any of `bits` is set.
    pub const fn has(self, bits: u32) -> bool {
        self.0 & bits != 0
    }

    /// The validity an output inherits from one of its inputs: an invalid input makes the
    /// output invalid with `INVALID_INPUT` plus the input's own reasons.
    pub const fn inherited(self) -> Validity {
        if self.0 == 0 {
            Validity(0)
        } else {
            Validity(self.0 | Self::INVALID_INPUT)
        }
    }

    /// Names of the set bits, separated by `|` (for logs and reports, not for inner loops).
    pub fn describe(self) -> String {
        if self.is_valid() {
            return "valid".into();
        }
        Self::NAMES
            .iter()
            .filter(|(b, _)| self.has(*b))
            .map(|(_, n)| *n)
            .collect::<Vec<_>>()
            .join("|")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn propagation_marks_invalid_input() {
        assert!(Validity::VALID.inherited().is_valid());
        let late = Validity(Validity::LATE);
        let out = late.inherited();
        assert!(out.has(Validity::INVALID_INPUT) && out.has(Validity::LATE));
        assert_eq!(out.describe(), "late|invalid_input");
    }
}
