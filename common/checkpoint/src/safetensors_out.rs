//! Writing a converted state dict as a safetensors file (f32 and int64 tensors, names kept).

use std::borrow::Cow;
use std::path::Path;

use safetensors::{Dtype, View};

use crate::{NamedTensor, PthError, TensorData, TorchCheckpoint};

/// A tensor as the safetensors writer sees it; bytes are produced when the writer asks.
struct Out<'a>(&'a NamedTensor);

impl View for Out<'_> {
    fn dtype(&self) -> Dtype {
        match self.0.data {
            TensorData::F32(_) => Dtype::F32,
            TensorData::I64(_) => Dtype::I64,
        }
    }

    fn shape(&self) -> &[usize] {
        &self.0.shape
    }

    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Owned(match &self.0.data {
            TensorData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            TensorData::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        })
    }

    fn data_len(&self) -> usize {
        match &self.0.data {
            TensorData::F32(v) => v.len() * 4,
            TensorData::I64(v) => v.len() * 8,
        }
    }
}

impl TorchCheckpoint {
    /// Writes every tensor to a safetensors file at `path` (f32 and int64, names unchanged).
    pub fn write_safetensors(&self, path: impl AsRef<Path>) -> Result<(), PthError> {
        let path = path.as_ref();
        let views = self.tensors.iter().map(|t| (t.name.clone(), Out(t)));
        safetensors::serialize_to_file(views, None, path).map_err(|source| PthError::Write {
            path: path.into(),
            source,
        })
    }
}
