//! Per-layer intermediate tensors of one frame, for parity (the `dbg.*` keys of the reference
//! export, `tests/reference/README.md` "Exports"). Recording allocates; the normal
//! [`super::Perception::forward`] path records nothing.

/// One recorded tensor.
#[derive(Clone, Debug, PartialEq)]
pub struct TraceEntry {
    /// Key without the frame prefix, e.g. `dbg.l1.det.anchor`.
    pub name: String,
    /// Values, row-major.
    pub data: Vec<f32>,
    /// Row indices (compared exactly) rather than floats.
    pub exact: bool,
}

/// The intermediates of one [`super::Perception::forward_traced`] call.
#[derive(Clone, Debug, Default)]
pub struct PerceptionTrace {
    entries: Vec<TraceEntry>,
}

impl PerceptionTrace {
    /// Everything recorded, in recording order.
    pub fn entries(&self) -> &[TraceEntry] {
        &self.entries
    }

    /// The entry called `name`.
    pub fn get(&self, name: &str) -> Option<&TraceEntry> {
        self.entries.iter().find(|e| e.name == name)
    }

    /// Forgets every entry.
    pub fn clear(&mut self) {
        self.entries.clear();
    }

    pub(crate) fn put(&mut self, name: String, data: &[f32]) {
        self.entries.push(TraceEntry {
            name,
            data: data.to_vec(),
            exact: false,
        });
    }

    pub(crate) fn put_idx(&mut self, name: String, idx: &[usize]) {
        self.entries.push(TraceEntry {
            name,
            data: idx.iter().map(|&i| i as f32).collect(),
            exact: true,
        });
    }
}
