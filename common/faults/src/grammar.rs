//! The fault-plan grammar, its help text and its parser.
//!
//! ```text
//! PROCESS=KIND[@key=value[,key=value...]]
//! ```
//!
//! Every refusal names the offending token and quotes [`GRAMMAR`], so a user who mistyped a
//! plan sees at once what would have been accepted.

use aligndrive_contracts::Stage;

use crate::plan::{Corruption, FaultKind, FaultParams, FaultPlan, Key};

/// The grammar, quoted by every parse error and by [`FAULT_HELP`].
pub const GRAMMAR: &str = "\
PROCESS=KIND[@key=value[,key=value...]]
  PROCESS     sensor | perception | drive_path | longitudinal | control | vehicle
  KIND        keys (required, [optional]); every kind also takes [seed=S]
  crash       frame=N                         abort (SIGABRT) at frame N
  exit        code=C, frame=N                 clean exit with code C (0..=255) at frame N
  hang        frame=N [ms=D]                  stop publishing from frame N for D ms (default: for ever)
  delay       ms=D [p=x, frame=N, frames=K]   wait D ms before publishing (with probability p)
  drop        p=x [frame=N, frames=K]         skip publishing with probability p
  duplicate   [p=x, frame=N, frames=K]        publish every sample twice (with probability p)
  freeze      [frame=N, frames=K]             from frame N, republish that sample with its old stamps
  corrupt     what=nan|inf|range|shape, frame=N (once) | from=N [frames=K]
              [n=K floats (default all), tensor=I (default whole payload), value=x (range, 1e9)]
  clock_skew  ms=D                            shift the process's stamps by D ms (D may be < 0)
  slow_start  ms=D                            report ready D ms late
  stop        frame=N                         SIGSTOP itself at frame N (wedged: no output, no heartbeat)
  N, K, S: integers >= 0; D: milliseconds >= 0 (but clock_skew); x: a probability in [0, 1]
  frame = the process's own publish count, from 0 (the sensor's equals the camera frame id)
  window: frames [N, N+K), default [N, for ever); frame defaults to 0 where optional
  e.g. longitudinal=crash@frame=40   perception=delay@ms=300,p=0.5   control=hang@frame=20,ms=2000
       drive_path=corrupt@what=nan,frame=10   perception=drop@p=0.3,seed=7   sensor=clock_skew@ms=-500";

/// Long help of the `--fault` flag of every binary and of `aligndrive run`.
pub const FAULT_HELP: &str = "\
Inject a fault into one process, deterministically (repeatable; at most one plan per process).

Grammar:
PROCESS=KIND[@key=value[,key=value...]]
  PROCESS     sensor | perception | drive_path | longitudinal | control | vehicle
  KIND        keys (required, [optional]); every kind also takes [seed=S]
  crash       frame=N                         abort (SIGABRT) at frame N
  exit        code=C, frame=N                 clean exit with code C (0..=255) at frame N
  hang        frame=N [ms=D]                  stop publishing from frame N for D ms (default: for ever)
  delay       ms=D [p=x, frame=N, frames=K]   wait D ms before publishing (with probability p)
  drop        p=x [frame=N, frames=K]         skip publishing with probability p
  duplicate   [p=x, frame=N, frames=K]        publish every sample twice (with probability p)
  freeze      [frame=N, frames=K]             from frame N, republish that sample with its old stamps
  corrupt     what=nan|inf|range|shape, frame=N (once) | from=N [frames=K]
              [n=K floats (default all), tensor=I (default whole payload), value=x (range, 1e9)]
  clock_skew  ms=D                            shift the process's stamps by D ms (D may be < 0)
  slow_start  ms=D                            report ready D ms late
  stop        frame=N                         SIGSTOP itself at frame N (wedged: no output, no heartbeat)
  N, K, S: integers >= 0; D: milliseconds >= 0 (but clock_skew); x: a probability in [0, 1]
  frame = the process's own publish count, from 0 (the sensor's equals the camera frame id)
  window: frames [N, N+K), default [N, for ever); frame defaults to 0 where optional
  e.g. longitudinal=crash@frame=40   perception=delay@ms=300,p=0.5   control=hang@frame=20,ms=2000
       drive_path=corrupt@what=nan,frame=10   perception=drop@p=0.3,seed=7   sensor=clock_skew@ms=-500

Sources, strongest first: --fault flags, the ALIGNDRIVE_FAULT environment variable (plans
separated by `;`), the configuration's [[faults]] entries (process = \"...\", plan = \"KIND@...\").
Random decisions use ChaCha8(seed ^ hash(process)) per frame: the same plan gives the same run.
A build without the `fault-injection` feature refuses every plan.";

/// Why a fault plan was refused. Every message names the offender and quotes [`GRAMMAR`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PlanError {
    /// Nothing but white space.
    #[error("empty fault plan\n\nfault plan grammar:\n{grammar}", grammar = GRAMMAR)]
    Empty,
    /// No `PROCESS=` in front of the kind.
    #[error(
        "fault plan `{input}`: expected PROCESS=KIND, found no `PROCESS=` before the kind\n\nfault plan grammar:\n{grammar}",
        grammar = GRAMMAR
    )]
    MissingProcess {
        /// The plan as given.
        input: String,
    },
    /// The process is not a pipeline stage.
    #[error(
        "fault plan `{input}`: unknown process `{process}`\n\nfault plan grammar:\n{grammar}",
        grammar = GRAMMAR
    )]
    UnknownProcess {
        /// The plan as given.
        input: String,
        /// The offending process name.
        process: String,
    },
    /// The kind is not one of the grammar.
    #[error(
        "fault plan `{input}`: unknown fault kind `{kind}`\n\nfault plan grammar:\n{grammar}",
        grammar = GRAMMAR
    )]
    UnknownKind {
        /// The plan as given.
        input: String,
        /// The offending kind.
        kind: String,
    },
    /// A parameter is not `key=value`.
    #[error(
        "fault plan `{input}`: parameter `{pair}` is not key=value\n\nfault plan grammar:\n{grammar}",
        grammar = GRAMMAR
    )]
    BadPair {
        /// The plan as given.
        input: String,
        /// The offending parameter.
        pair: String,
    },
    /// The key is unknown, or not one the kind takes.
    #[error(
        "fault plan `{input}`: `{kind}` takes no key `{key}` (it takes: {allowed})\n\nfault plan grammar:\n{grammar}",
        grammar = GRAMMAR
    )]
    UnknownKey {
        /// The plan as given.
        input: String,
        /// The kind.
        kind: FaultKind,
        /// The offending key.
        key: String,
        /// The keys the kind takes, comma separated.
        allowed: String,
    },
    /// A key was given twice.
    #[error(
        "fault plan `{input}`: key `{key}` given twice\n\nfault plan grammar:\n{grammar}",
        grammar = GRAMMAR
    )]
    DuplicateKey {
        /// The plan as given.
        input: String,
        /// The key.
        key: Key,
    },
    /// A value does not parse.
    #[error(
        "fault plan `{input}`: `{key}={value}`: expected {expected}\n\nfault plan grammar:\n{grammar}",
        grammar = GRAMMAR,
        expected = key.expected()
    )]
    BadValue {
        /// The plan as given.
        input: String,
        /// The key.
        key: Key,
        /// The offending value.
        value: String,
    },
    /// `p` outside [0, 1].
    #[error(
        "fault plan `{input}`: probability `p={value}` is outside [0, 1]\n\nfault plan grammar:\n{grammar}",
        grammar = GRAMMAR
    )]
    ProbabilityOutOfRange {
        /// The plan as given.
        input: String,
        /// The offending value.
        value: String,
    },
    /// A negative duration where only a clock offset may be negative.
    #[error(
        "fault plan `{input}`: `{key}={value}` is negative; only clock_skew takes a negative ms\n\nfault plan grammar:\n{grammar}",
        grammar = GRAMMAR
    )]
    NegativeDuration {
        /// The plan as given.
        input: String,
        /// The key.
        key: Key,
        /// The offending value.
        value: i64,
    },
    /// A required key is missing.
    #[error(
        "fault plan `{input}`: `{kind}` needs `{key}`\n\nfault plan grammar:\n{grammar}",
        grammar = GRAMMAR
    )]
    MissingKey {
        /// The plan as given.
        input: String,
        /// The kind.
        kind: FaultKind,
        /// The missing key (or alternatives).
        key: String,
    },
    /// Two keys that exclude each other.
    #[error(
        "fault plan `{input}`: `{first}` and `{second}` exclude each other\n\nfault plan grammar:\n{grammar}",
        grammar = GRAMMAR
    )]
    Conflict {
        /// The plan as given.
        input: String,
        /// One key.
        first: String,
        /// The other.
        second: String,
    },
    /// Two plans for one process in one source.
    #[error(
        "two fault plans for `{process}` in {source_name}: `{first}` and `{second}` (at most one per process)\n\nfault plan grammar:\n{grammar}",
        grammar = GRAMMAR
    )]
    DuplicateProcess {
        /// The process.
        process: Stage,
        /// Where both came from (`--fault`, `ALIGNDRIVE_FAULT`, `[[faults]]`).
        source_name: &'static str,
        /// The first plan.
        first: String,
        /// The second plan.
        second: String,
    },
    /// The environment variable is not UTF-8.
    #[error("ALIGNDRIVE_FAULT is not valid UTF-8\n\nfault plan grammar:\n{grammar}", grammar = GRAMMAR)]
    EnvNotUnicode,
    /// The `[[faults]]` section does not parse.
    #[error(
        "configuration [[faults]]: {detail}\n(each entry: process = \"PROCESS\", plan = \"KIND[@key=value,...]\")\n\nfault plan grammar:\n{grammar}",
        grammar = GRAMMAR
    )]
    Section {
        /// The TOML error.
        detail: String,
    },
}

impl FaultPlan {
    /// Parses `PROCESS=KIND[@key=value,...]` (a `--fault` value, one entry of
    /// `ALIGNDRIVE_FAULT`).
    pub fn parse(input: &str) -> Result<FaultPlan, PlanError> {
        let text = input.trim();
        if text.is_empty() {
            return Err(PlanError::Empty);
        }
        let missing = || PlanError::MissingProcess {
            input: text.to_string(),
        };
        let (process, rest) = text.split_once('=').ok_or_else(missing)?;
        if process.contains('@') {
            return Err(missing());
        }
        Self::parse_for(process.trim(), rest, text)
    }

    /// Parses `KIND[@key=value,...]` for the process called `process` (a `[[faults]]` entry).
    pub fn parse_label(process: &str, label: &str) -> Result<FaultPlan, PlanError> {
        let input = format!("{}={}", process.trim(), label.trim());
        Self::parse_for(process.trim(), label, &input)
    }

    fn parse_for(process: &str, label: &str, input: &str) -> Result<FaultPlan, PlanError> {
        let process = Stage::from_name(process).ok_or_else(|| PlanError::UnknownProcess {
            input: input.to_string(),
            process: process.to_string(),
        })?;
        let (kind_text, pairs) = match label.split_once('@') {
            Some((k, p)) => (k.trim(), Some(p)),
            None => (label.trim(), None),
        };
        let kind = FaultKind::from_name(kind_text).ok_or_else(|| PlanError::UnknownKind {
            input: input.to_string(),
            kind: kind_text.to_string(),
        })?;
        let mut params = FaultParams::default();
        let mut given: Vec<Key> = Vec::new();
        for pair in pairs.into_iter().flat_map(|p| p.split(',')) {
            let bad_pair = || PlanError::BadPair {
                input: input.to_string(),
                pair: pair.trim().to_string(),
            };
            let (k, v) = pair.split_once('=').ok_or_else(bad_pair)?;
            let (k, v) = (k.trim(), v.trim());
            if k.is_empty() || v.is_empty() {
                return Err(bad_pair());
            }
            let key = Key::from_name(k)
                .filter(|key| kind.accepts(*key))
                .ok_or_else(|| PlanError::UnknownKey {
                    input: input.to_string(),
                    kind,
                    key: k.to_string(),
                    allowed: allowed_keys(kind),
                })?;
            if given.contains(&key) {
                return Err(PlanError::DuplicateKey {
                    input: input.to_string(),
                    key,
                });
            }
            given.push(key);
            set_value(&mut params, kind, key, v, input)?;
        }
        check_combination(kind, &params, &given, input)?;
        Ok(FaultPlan {
            process,
            kind,
            params,
        })
    }
}

fn allowed_keys(kind: FaultKind) -> String {
    let names: Vec<&str> = kind
        .required()
        .iter()
        .chain(kind.optional())
        .map(|k| k.name())
        .collect();
    names.join(", ")
}

fn set_value(
    params: &mut FaultParams,
    kind: FaultKind,
    key: Key,
    value: &str,
    input: &str,
) -> Result<(), PlanError> {
    let bad = || PlanError::BadValue {
        input: input.to_string(),
        key,
        value: value.to_string(),
    };
    let uint = || value.parse::<u64>().map_err(|_| bad());
    match key {
        Key::Frame => params.frame = Some(uint()?),
        Key::From => params.from = Some(uint()?),
        Key::Frames => params.frames = Some(uint()?),
        Key::N => params.n = Some(uint()?),
        Key::Tensor => params.tensor = Some(uint()?),
        Key::Seed => params.seed = Some(uint()?),
        Key::Ms => {
            let ms = value.parse::<i64>().map_err(|_| bad())?;
            if ms < 0 && !kind.signed_ms() {
                return Err(PlanError::NegativeDuration {
                    input: input.to_string(),
                    key,
                    value: ms,
                });
            }
            params.ms = Some(ms);
        }
        Key::P => {
            let p = value.parse::<f64>().map_err(|_| bad())?;
            if !(0.0..=1.0).contains(&p) {
                return Err(PlanError::ProbabilityOutOfRange {
                    input: input.to_string(),
                    value: value.to_string(),
                });
            }
            params.p = Some(p);
        }
        Key::Code => params.code = Some(value.parse::<u8>().map_err(|_| bad())?),
        Key::What => params.what = Some(Corruption::from_name(value).ok_or_else(bad)?),
        Key::Value => {
            let x = value.parse::<f32>().map_err(|_| bad())?;
            if !x.is_finite() {
                return Err(bad());
            }
            params.value = Some(x);
        }
    }
    Ok(())
}

fn check_combination(
    kind: FaultKind,
    params: &FaultParams,
    given: &[Key],
    input: &str,
) -> Result<(), PlanError> {
    if let Some(key) = kind.required().iter().find(|k| !given.contains(k)) {
        return Err(PlanError::MissingKey {
            input: input.to_string(),
            kind,
            key: key.name().to_string(),
        });
    }
    let conflict = |a: &str, b: &str| PlanError::Conflict {
        input: input.to_string(),
        first: a.to_string(),
        second: b.to_string(),
    };
    if kind == FaultKind::Corrupt {
        match (params.frame, params.from) {
            (None, None) => {
                return Err(PlanError::MissingKey {
                    input: input.to_string(),
                    kind,
                    key: "frame (once) or from (from that frame on)".into(),
                });
            }
            (Some(_), Some(_)) => return Err(conflict("frame", "from")),
            (Some(_), None) if params.frames.is_some() => {
                return Err(conflict("frame", "frames (a window needs from=N)"));
            }
            _ => {}
        }
        if params.value.is_some() && params.what != Some(Corruption::OutOfRange) {
            let what = params.what.map_or("?", Corruption::name);
            return Err(conflict(
                "value",
                &format!("what={what} (value is for what=range)"),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(s: &str) -> PlanError {
        match FaultPlan::parse(s) {
            Ok(p) => panic!("`{s}` parsed as {p:?}"),
            Err(e) => e,
        }
    }

    #[test]
    fn the_issue_examples_parse_and_render_back() {
        for s in [
            "longitudinal=crash@frame=40",
            "perception=delay@ms=300,p=0.5",
            "drive_path=corrupt@what=nan,frame=10",
            "control=hang@ms=2000,frame=20",
            "perception=drop@p=0.3,seed=7",
            "sensor=clock_skew@ms=-500",
            "longitudinal=exit@code=3,frame=5",
            "vehicle=duplicate",
            "perception=freeze@frame=12,frames=20",
            "drive_path=corrupt@what=range,from=3,frames=2,n=4,tensor=1,value=-5",
            "control=slow_start@ms=3000",
        ] {
            let p = FaultPlan::parse(s).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(p.to_string(), s, "canonical form");
            assert_eq!(FaultPlan::parse(&p.to_string()), Ok(p));
        }
    }

    #[test]
    fn canonical_order_and_whitespace() {
        let p = FaultPlan::parse("  control = hang @ frame = 20 , ms = 2000 ").unwrap();
        assert_eq!(p.process, Stage::Control);
        assert_eq!(p.kind, FaultKind::Hang);
        assert_eq!(p.params.frame, Some(20));
        assert_eq!(p.to_string(), "control=hang@ms=2000,frame=20");
        let q = FaultPlan::parse_label("longitudinal", "exit@frame=5,code=3").unwrap();
        assert_eq!(q.to_string(), "longitudinal=exit@code=3,frame=5");
    }

    #[test]
    fn every_error_names_the_offender_and_quotes_the_grammar() {
        let cases: [(&str, &str); 17] = [
            ("", "empty fault plan"),
            ("crash@frame=4", "no `PROCESS=`"),
            ("planner=crash@frame=4", "unknown process `planner`"),
            ("control=explode@frame=4", "unknown fault kind `explode`"),
            ("control=crash@frame", "parameter `frame` is not key=value"),
            ("control=crash@", "parameter `` is not key=value"),
            ("control=crash@frame=1,color=red", "takes no key `color`"),
            (
                "control=delay@ms=5,code=3",
                "`delay` takes no key `code` (it takes: ms, p, frame, frames, seed)",
            ),
            ("control=crash@frame=1,frame=2", "key `frame` given twice"),
            (
                "control=crash@frame=-1",
                "`frame=-1`: expected a non-negative integer",
            ),
            (
                "control=drop@p=1.5",
                "probability `p=1.5` is outside [0, 1]",
            ),
            (
                "control=drop@p=-0.1",
                "probability `p=-0.1` is outside [0, 1]",
            ),
            (
                "control=delay@ms=-5",
                "`ms=-5` is negative; only clock_skew",
            ),
            ("control=exit@frame=5", "`exit` needs `code`"),
            (
                "control=corrupt@what=nan",
                "`corrupt` needs `frame (once) or from",
            ),
            (
                "control=corrupt@what=nan,frame=1,from=2",
                "`frame` and `from` exclude each other",
            ),
            (
                "control=exit@code=256,frame=1",
                "`code=256`: expected an exit code in 0..=255",
            ),
        ];
        for (input, needle) in cases {
            let msg = err(input).to_string();
            assert!(msg.contains(needle), "`{input}`: `{msg}` lacks `{needle}`");
            assert!(
                msg.contains(GRAMMAR),
                "`{input}`: the error does not quote the grammar"
            );
        }
        assert!(matches!(
            err("control=corrupt@what=blue,frame=1"),
            PlanError::BadValue { key: Key::What, .. }
        ));
        assert!(matches!(
            err("control=corrupt@what=nan,frame=1,value=3"),
            PlanError::Conflict { .. }
        ));
        assert!(matches!(
            err("control=corrupt@what=range,frame=1,value=inf"),
            PlanError::BadValue { .. }
        ));
        assert!(matches!(
            err("control=drop@p=NaN"),
            PlanError::ProbabilityOutOfRange { .. }
        ));
    }

    #[test]
    fn docs_quote_the_grammar_and_their_examples_parse() {
        let doc = include_str!("../../../docs/faults.md");
        assert!(
            doc.contains(GRAMMAR),
            "docs/faults.md must quote GRAMMAR verbatim"
        );
        let mut n = 0;
        for line in doc.lines().filter(|l| l.starts_with("| `")) {
            let plan = line.split('`').nth(1).unwrap_or_default();
            if plan.contains('=')
                && !plan.contains("--fault")
                && plan
                    .split('=')
                    .next()
                    .is_some_and(|p| Stage::from_name(p).is_some())
            {
                FaultPlan::parse(plan).unwrap_or_else(|e| panic!("docs example `{plan}`: {e}"));
                n += 1;
            }
        }
        assert!(n >= 10, "found {n} examples");
    }

    #[test]
    fn help_embeds_the_grammar() {
        assert!(FAULT_HELP.contains(GRAMMAR));
        for k in FaultKind::ALL {
            assert!(GRAMMAR.contains(k.name()), "{k} missing from the grammar");
        }
    }
}
