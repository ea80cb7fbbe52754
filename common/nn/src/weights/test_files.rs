//! Test helpers shared by the weight tests: temporary paths and raw safetensors files.

use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, View};

use super::{CheckpointError, LoadProblem};

/// A fresh path in this process's temporary directory.
pub(super) fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("aligndrive-nn-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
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
