//! The dotted-path builder every module loads its tensors through.

use std::fmt;

use super::source::Backend;
use super::{CheckpointError, Init, LoadReport, Tensor, WeightSource};

/// A weight-path builder: a [`WeightSource`] plus a dotted prefix. Cheap to clone.
#[derive(Clone, Debug)]
pub struct Vb {
    pub(super) source: WeightSource,
    pub(super) prefix: String,
}

impl Vb {
    /// Push a path component: `vb.pp("layers").pp(3)` → prefix `layers.3`.
    pub fn pp(&self, part: impl fmt::Display) -> Vb {
        Vb {
            source: self.source.clone(),
            prefix: self.path(part),
        }
    }

    /// The full dotted name of `name` under this prefix.
    pub fn path(&self, name: impl fmt::Display) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// The current prefix (empty at the root).
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The shared source.
    pub fn source(&self) -> &WeightSource {
        &self.source
    }

    /// Requests tensor `name` of `shape`. Never fails: problems are recorded (see
    /// [`Vb::finish`]) and a zero tensor of `shape` is returned in their place. `init` is used
    /// only by the generator.
    pub fn get(&self, shape: &[usize], name: &str, init: Init) -> Tensor {
        let full = self.path(name);
        self.source.lock().get(&full, shape, init)
    }

    /// Marks `name` under this prefix as consumed if the checkpoint has it (under its own name or
    /// an alias twin), without loading it — for buffers like BN's `num_batches_tracked`.
    pub fn ignore(&self, name: &str) {
        let full = self.path(name);
        let mut st = self.source.lock();
        let (twins, _) = st.twins(&full);
        let present: Vec<String> = match &st.backend {
            Backend::Checkpoint(ck) => std::iter::once(full)
                .chain(twins)
                .filter(|n| ck.tensors.contains_key(n))
                .collect(),
            Backend::Generator { .. } => Vec::new(),
        };
        st.used.extend(present);
    }

    /// Declares `self.path(alias) ≡ self.path(canonical)`: e.g. on the head's vb,
    /// `vb.alias("ego_anchor_encoder", "det_anchor_encoder")`. See the module docs.
    pub fn alias(&self, alias: &str, canonical: &str) {
        self.source.alias(&self.path(alias), &self.path(canonical));
    }

    /// Same as [`WeightSource::finish`].
    pub fn finish(&self, allow_unexpected: bool) -> Result<LoadReport, CheckpointError> {
        self.source.finish(allow_unexpected)
    }
}
