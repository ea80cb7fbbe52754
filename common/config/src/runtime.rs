//! `[runtime]`: processes, topics, deadlines and the safe stop (owned by the runtime issue).

use serde::Deserialize;

/// Runtime settings.
#[derive(Debug, Clone, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {}

impl RuntimeConfig {
    pub(crate) fn validate(&self, _p: &mut Vec<(String, String)>) {}
}
