//! The validated fault plan of one process: which process, which kind, which parameters.
//!
//! A plan is built by the parser ([`FaultPlan::parse`], grammar in [`crate::GRAMMAR`]) and
//! renders back to the same canonical text (`Display`), so a plan printed in a report can be
//! pasted into `--fault` to reproduce the run.

use std::fmt;
use std::time::Duration;

use aligndrive_contracts::Stage;

/// What a process does wrong on purpose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[non_exhaustive]
pub enum FaultKind {
    /// `std::process::abort` at frame N (SIGABRT, no clean-up: peers see a dead node).
    Crash,
    /// Clean exit with a code at frame N (ports are dropped: peers see the producer leave).
    Exit,
    /// Stop publishing (the whole loop blocks) from frame N, for `ms` or for ever.
    Hang,
    /// Add `ms` before publishing, on every frame or with probability `p`.
    Delay,
    /// Skip publishing with probability `p`.
    Drop,
    /// Publish every sample twice (with probability `p`).
    Duplicate,
    /// Republish the last fresh sample, with its old stamps, instead of new ones.
    Freeze,
    /// Write NaN, infinity or out-of-range values into the payload, or a wrong declared shape
    /// into the header, at frame N or from frame N on.
    Corrupt,
    /// Shift every stamp the process writes by `ms` (may be negative).
    ClockSkew,
    /// Delay readiness by `ms`.
    SlowStart,
    /// Send itself SIGSTOP at frame N (a wedged process: no output, no heartbeat, no exit).
    Stop,
}

impl FaultKind {
    /// Every kind, in the order of the grammar and the matrix.
    pub const ALL: [FaultKind; 11] = [
        FaultKind::Crash,
        FaultKind::Exit,
        FaultKind::Hang,
        FaultKind::Delay,
        FaultKind::Drop,
        FaultKind::Duplicate,
        FaultKind::Freeze,
        FaultKind::Corrupt,
        FaultKind::ClockSkew,
        FaultKind::SlowStart,
        FaultKind::Stop,
    ];

    /// The name used in the grammar (`clock_skew`).
    pub const fn name(self) -> &'static str {
        match self {
            FaultKind::Crash => "crash",
            FaultKind::Exit => "exit",
            FaultKind::Hang => "hang",
            FaultKind::Delay => "delay",
            FaultKind::Drop => "drop",
            FaultKind::Duplicate => "duplicate",
            FaultKind::Freeze => "freeze",
            FaultKind::Corrupt => "corrupt",
            FaultKind::ClockSkew => "clock_skew",
            FaultKind::SlowStart => "slow_start",
            FaultKind::Stop => "stop",
        }
    }

    /// The kind with this grammar name.
    pub fn from_name(s: &str) -> Option<FaultKind> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }

    /// Keys the kind must be given (`corrupt` needs one of `frame` / `from` besides `what`;
    /// that rule is checked apart).
    pub const fn required(self) -> &'static [Key] {
        match self {
            FaultKind::Crash | FaultKind::Stop => &[Key::Frame],
            FaultKind::Exit => &[Key::Code, Key::Frame],
            FaultKind::Hang => &[Key::Frame],
            FaultKind::Delay => &[Key::Ms],
            FaultKind::Drop => &[Key::P],
            FaultKind::Duplicate | FaultKind::Freeze => &[],
            FaultKind::Corrupt => &[Key::What],
            FaultKind::ClockSkew | FaultKind::SlowStart => &[Key::Ms],
        }
    }

    /// Keys the kind may be given (`seed` is accepted by every kind).
    pub const fn optional(self) -> &'static [Key] {
        match self {
            FaultKind::Crash
            | FaultKind::Exit
            | FaultKind::ClockSkew
            | FaultKind::SlowStart
            | FaultKind::Stop => &[Key::Seed],
            FaultKind::Hang => &[Key::Ms, Key::Seed],
            FaultKind::Delay => &[Key::P, Key::Frame, Key::Frames, Key::Seed],
            FaultKind::Drop => &[Key::Frame, Key::Frames, Key::Seed],
            FaultKind::Duplicate => &[Key::P, Key::Frame, Key::Frames, Key::Seed],
            FaultKind::Freeze => &[Key::Frame, Key::Frames, Key::Seed],
            FaultKind::Corrupt => &[
                Key::Frame,
                Key::From,
                Key::Frames,
                Key::N,
                Key::Tensor,
                Key::Value,
                Key::Seed,
            ],
        }
    }

    /// True when the kind accepts `key`.
    pub fn accepts(self, key: Key) -> bool {
        self.required().contains(&key) || self.optional().contains(&key)
    }

    /// Whether `ms` may be negative (only a clock offset may).
    pub const fn signed_ms(self) -> bool {
        matches!(self, FaultKind::ClockSkew)
    }
}

impl fmt::Display for FaultKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A parameter key of the grammar.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[non_exhaustive]
pub enum Key {
    /// `frame=N`: the trigger frame (start of the window; `corrupt`: that frame only).
    Frame,
    /// `from=N` (`corrupt`): every frame from N on.
    From,
    /// `frames=K`: length of the window in frames (default: for ever).
    Frames,
    /// `ms=D`: a duration in milliseconds (`clock_skew`: a signed offset).
    Ms,
    /// `p=x`: a probability in [0, 1].
    P,
    /// `code=C`: exit code, 0..=255.
    Code,
    /// `what=nan|inf|range|shape` (`corrupt`).
    What,
    /// `n=K` (`corrupt`): how many floats to corrupt (default: every float of the span).
    N,
    /// `tensor=I` (`corrupt`): only the I-th declared tensor (default: the whole payload).
    Tensor,
    /// `value=x` (`corrupt@what=range`): the out-of-range value (default 1e9).
    Value,
    /// `seed=S`: the seed of the random decisions (default 0).
    Seed,
}

impl Key {
    /// Every key, in canonical rendering order.
    pub const ALL: [Key; 11] = [
        Key::What,
        Key::Code,
        Key::Ms,
        Key::P,
        Key::Frame,
        Key::From,
        Key::Frames,
        Key::N,
        Key::Tensor,
        Key::Value,
        Key::Seed,
    ];

    /// The name used in the grammar.
    pub const fn name(self) -> &'static str {
        match self {
            Key::Frame => "frame",
            Key::From => "from",
            Key::Frames => "frames",
            Key::Ms => "ms",
            Key::P => "p",
            Key::Code => "code",
            Key::What => "what",
            Key::N => "n",
            Key::Tensor => "tensor",
            Key::Value => "value",
            Key::Seed => "seed",
        }
    }

    /// The key with this name.
    pub fn from_name(s: &str) -> Option<Key> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }

    /// What a value of this key looks like (for error messages).
    pub const fn expected(self) -> &'static str {
        match self {
            Key::Frame | Key::From | Key::Frames | Key::N | Key::Tensor | Key::Seed => {
                "a non-negative integer"
            }
            Key::Ms => "an integer number of milliseconds",
            Key::P => "a probability in [0, 1]",
            Key::Code => "an exit code in 0..=255",
            Key::What => "one of nan, inf, range, shape",
            Key::Value => "a finite number",
        }
    }
}

impl fmt::Display for Key {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What `corrupt` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Corruption {
    /// `what=nan`: quiet NaN.
    Nan,
    /// `what=inf`: +infinity.
    Inf,
    /// `what=range`: a finite value far outside any physical range (`value`, default 1e9).
    OutOfRange,
    /// `what=shape`: the header declares a wrong first dimension for the tensor (the payload is
    /// left as it is), so the consumer's layout check must refuse it.
    Shape,
}

impl Corruption {
    /// The grammar name.
    pub const fn name(self) -> &'static str {
        match self {
            Corruption::Nan => "nan",
            Corruption::Inf => "inf",
            Corruption::OutOfRange => "range",
            Corruption::Shape => "shape",
        }
    }

    /// The corruption with this grammar name.
    pub fn from_name(s: &str) -> Option<Corruption> {
        [
            Corruption::Nan,
            Corruption::Inf,
            Corruption::OutOfRange,
            Corruption::Shape,
        ]
        .into_iter()
        .find(|c| c.name() == s)
    }
}

/// Default out-of-range value of `corrupt@what=range`.
pub const DEFAULT_OUT_OF_RANGE: f32 = 1.0e9;

/// The validated parameters of a plan. `None` means "not given": the accessors apply the
/// documented defaults, and rendering shows only what was given.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FaultParams {
    /// `frame`.
    pub frame: Option<u64>,
    /// `from`.
    pub from: Option<u64>,
    /// `frames`.
    pub frames: Option<u64>,
    /// `ms` (only `clock_skew` may be negative).
    pub ms: Option<i64>,
    /// `p`.
    pub p: Option<f64>,
    /// `code`.
    pub code: Option<u8>,
    /// `what`.
    pub what: Option<Corruption>,
    /// `n`.
    pub n: Option<u64>,
    /// `tensor`.
    pub tensor: Option<u64>,
    /// `value`.
    pub value: Option<f32>,
    /// `seed`.
    pub seed: Option<u64>,
}

impl FaultParams {
    /// First frame the fault acts on (`frame` or `from`, default 0).
    pub fn start_frame(&self) -> u64 {
        self.frame.or(self.from).unwrap_or(0)
    }

    /// Length of the window in frames (`None`: for ever). `corrupt@frame=N` lasts one frame.
    pub fn window(&self, kind: FaultKind) -> Option<u64> {
        if kind == FaultKind::Corrupt && self.from.is_none() {
            return Some(1);
        }
        self.frames
    }

    /// True when `frame` lies in the window `[start, start + frames)`.
    pub fn in_window(&self, kind: FaultKind, frame: u64) -> bool {
        let start = self.start_frame();
        frame >= start && self.window(kind).is_none_or(|k| frame - start < k)
    }

    /// `ms` as a non-negative duration (`None` when not given).
    pub fn duration(&self) -> Option<Duration> {
        self.ms.map(|ms| Duration::from_millis(ms.max(0) as u64))
    }

    /// `p`, default 1 (always).
    pub fn probability(&self) -> f64 {
        self.p.unwrap_or(1.0)
    }

    /// `seed`, default 0.
    pub fn seed(&self) -> u64 {
        self.seed.unwrap_or(0)
    }

    /// Value of `key` rendered as in the grammar, if given.
    pub fn render(&self, key: Key) -> Option<String> {
        match key {
            Key::Frame => self.frame.map(|v| v.to_string()),
            Key::From => self.from.map(|v| v.to_string()),
            Key::Frames => self.frames.map(|v| v.to_string()),
            Key::Ms => self.ms.map(|v| v.to_string()),
            Key::P => self.p.map(|v| v.to_string()),
            Key::Code => self.code.map(|v| v.to_string()),
            Key::What => self.what.map(|v| v.name().to_string()),
            Key::N => self.n.map(|v| v.to_string()),
            Key::Tensor => self.tensor.map(|v| v.to_string()),
            Key::Value => self.value.map(|v| v.to_string()),
            Key::Seed => self.seed.map(|v| v.to_string()),
        }
    }
}

/// The fault plan of one process.
#[derive(Debug, Clone, PartialEq)]
pub struct FaultPlan {
    /// The process that misbehaves.
    pub process: Stage,
    /// How.
    pub kind: FaultKind,
    /// With which parameters (validated against `kind`).
    pub params: FaultParams,
}

impl FaultPlan {
    /// The plan without its process: `KIND[@key=value,...]` (the `plan` of a config entry,
    /// the `fault` of a matrix result).
    pub fn label(&self) -> String {
        let mut s = self.kind.name().to_string();
        let mut sep = '@';
        for key in Key::ALL {
            if let Some(v) = self.params.render(key) {
                s.push(sep);
                s.push_str(key.name());
                s.push('=');
                s.push_str(&v);
                sep = ',';
            }
        }
        s
    }
}

impl fmt::Display for FaultPlan {
    /// `PROCESS=KIND[@key=value,...]`, parseable by [`FaultPlan::parse`].
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}={}", self.process.name(), self.label())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_tables_are_consistent() {
        for k in FaultKind::ALL {
            assert_eq!(FaultKind::from_name(k.name()), Some(k));
            for r in k.required() {
                assert!(
                    !k.optional().contains(r),
                    "{k}: {r} both required and optional"
                );
            }
        }
        for k in Key::ALL {
            assert_eq!(Key::from_name(k.name()), Some(k));
        }
        assert_eq!(Corruption::from_name("range"), Some(Corruption::OutOfRange));
    }

    #[test]
    fn windows() {
        let p = FaultParams {
            frame: Some(5),
            frames: Some(2),
            ..FaultParams::default()
        };
        let w: Vec<bool> = (3..9).map(|f| p.in_window(FaultKind::Drop, f)).collect();
        assert_eq!(w, [false, false, true, true, false, false]);
        // corrupt@frame=N lasts one frame, corrupt@from=N for ever.
        let once = FaultParams {
            frame: Some(4),
            ..FaultParams::default()
        };
        assert!(once.in_window(FaultKind::Corrupt, 4) && !once.in_window(FaultKind::Corrupt, 5));
        let from = FaultParams {
            from: Some(4),
            ..FaultParams::default()
        };
        assert!(from.in_window(FaultKind::Corrupt, 4_000));
    }
}
