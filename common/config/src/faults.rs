//! `[[faults]]`: per-process fault plans (the grammar and its checks live in `aligndrive-faults`).

use serde::{Deserialize, Serialize};

/// One `[[faults]]` entry: `process = "perception"`, `plan = "delay@ms=300,p=0.5"`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultSpec {
    /// The process (`perception`).
    pub process: String,
    /// `KIND[@key=value,...]` (`delay@ms=300,p=0.5`).
    pub plan: String,
}
