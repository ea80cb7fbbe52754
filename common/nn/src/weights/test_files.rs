//! Test helpers shared by the weight tests: temporary paths and raw safetensors files.

use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, View};

use super::{CheckpointError, LoadProblem};

/// `name` in a fresh temporary directory, which is removed when the returned guard drops (keep
/// it bound, e.g. `let (_dir, path) = tmp(..)`, for as long as the path is used).
pub(super) fn tmp(name: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::Builder::new()
        .prefix("aligndrive-nn-")
        .tempdir()
        .unwrap();
    let path = dir.path().join(name);
    (dir, path)
}

/// A raw safetensors file from (name, dtype, shape, bytes).
pub(super) fn write_raw(path: &Path, tensors: &[(&str, Dtype, Vec<usize>, Vec<u8>)]) {
    struct Raw(Dtype, Vec<usize>, Vec<u8>);
    impl View for Raw {
        fn dtype(&self) -> Dtype {
            self.0
        }
        fn shape(&self) -> &[usize] {
            &self.1
        }
        fn data(&self) -> std::borrow::Cow<'_, [u8]> {
            std::borrow::Cow::Borrowed(&self.2)
        }
        fn data_len(&self) -> usize {
            self.2.len()
        }
    }
    let v: Vec<(String, Raw)> = tensors
        .iter()
        .map(|(n, d, s, b)| (n.to_string(), Raw(*d, s.clone(), b.clone())))
        .collect();
    safetensors::tensor::serialize_to_file(v, None, path).unwrap();
}

/// Little-endian bytes of f32 values.
pub(super) fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The problems of a validation error (panics on any other error).
pub(super) fn problems(err: CheckpointError) -> Vec<LoadProblem> {
    match err {
        CheckpointError::Validation { problems, .. } => problems,
        other => panic!("expected validation error, got {other}"),
    }
}
