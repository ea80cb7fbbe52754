//! Reading safetensors checkpoints (memory-mapped) into fp32 tensors.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use safetensors::tensor::{Dtype, SafeTensors};

use super::CheckpointError;
#[cfg(test)]
use super::LoadProblem;

#[derive(Debug)]
pub(super) struct StoredTensor {
    pub(super) shape: Vec<usize>,
    /// `Err(dtype name)` for non-float tensors.
    pub(super) data: Result<Arc<[f32]>, String>,
}

/// A checkpoint held as fp32 tensors (f16/bf16/f64 converted at load; other dtypes kept as markers
/// so requests for them report [`LoadProblem::NotFloat`]).
#[derive(Debug, Default)]
pub struct Checkpoint {
    pub(super) tensors: HashMap<String, StoredTensor>,
    pub(super) desc: String,
}

fn le_f32(b: &[u8]) -> f32 {
    f32::from_le_bytes([b[0], b[1], b[2], b[3]])
}

fn convert(dtype: Dtype, bytes: &[u8]) -> Result<Vec<f32>, String> {
    Ok(match dtype {
        Dtype::F32 => bytes.chunks_exact(4).map(le_f32).collect(),
        Dtype::F16 => bytes
            .chunks_exact(2)
            .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        Dtype::BF16 => bytes
            .chunks_exact(2)
            .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        Dtype::F64 => bytes
            .chunks_exact(8)
            .map(|b| {
                let mut a = [0u8; 8];
                a.copy_from_slice(b);
                f64::from_le_bytes(a) as f32
            })
            .collect(),
        other => return Err(format!("{other:?}")),
    })
}

impl Checkpoint {
    /// Memory-maps and parses a `.safetensors` file, converting float tensors to f32.
    ///
    /// Truncated files and absurd headers yield [`CheckpointError::Format`], never a panic.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, CheckpointError> {
        let path = path.as_ref();
        let io = |source| CheckpointError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = std::fs::File::open(path).map_err(io)?;
        // SAFETY: the map is read-only and only lives for this function; the data is copied
        // (converted to f32) before returning. Concurrent truncation by another process could
        // fault, which is the documented memmap caveat for checkpoint files we own.
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(io)?;
        let mut ck = Self::from_bytes_inner(&mmap, path)?;
        ck.desc = format!("`{}`", path.display());
        tracing::debug!(path = %path.display(), tensors = ck.tensors.len(), "checkpoint loaded");
        Ok(ck)
    }

    /// Parses an in-memory safetensors buffer.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, CheckpointError> {
        Self::from_bytes_inner(bytes, Path::new("<memory>"))
    }

    fn from_bytes_inner(bytes: &[u8], path: &Path) -> Result<Self, CheckpointError> {
        let st = SafeTensors::deserialize(bytes).map_err(|source| CheckpointError::Format {
            path: path.to_path_buf(),
            source,
        })?;
        let mut tensors = HashMap::with_capacity(st.len());
        for (name, view) in st.iter() {
            let data = convert(view.dtype(), view.data()).map(Arc::from);
            tensors.insert(
                name.to_string(),
                StoredTensor {
                    shape: view.shape().to_vec(),
                    data,
                },
            );
        }
        Ok(Self {
            tensors,
            desc: format!("`{}`", path.display()),
        })
    }

    /// Builds a checkpoint from in-memory `(name, shape, values)` triples.
    pub fn from_tensors(
        tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
    ) -> Result<Self, CheckpointError> {
        let mut map = HashMap::with_capacity(tensors.len());
        for (name, shape, data) in tensors {
            let n: usize = shape.iter().product();
            if n != data.len() {
                return Err(CheckpointError::InvalidTensor {
                    reason: format!("shape {shape:?} needs {n} values, got {}", data.len()),
                    name,
                });
            }
            if map.contains_key(&name) {
                return Err(CheckpointError::InvalidTensor {
                    name,
                    reason: "duplicate name".into(),
                });
            }
            map.insert(
                name,
                StoredTensor {
                    shape,
                    data: Ok(data.into()),
                },
            );
        }
        Ok(Self {
            tensors: map,
            desc: "in-memory tensors".into(),
        })
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// `true` if the checkpoint holds no tensor.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// All tensor names, sorted.
    pub fn names(&self) -> Vec<&str> {
        let mut v: Vec<&str> = self.tensors.keys().map(String::as_str).collect();
        v.sort_unstable();
        v
    }

    /// The shape of a tensor, if present.
    pub fn shape(&self, name: &str) -> Option<&[usize]> {
        self.tensors.get(name).map(|t| t.shape.as_slice())
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::test_files::{f32_bytes, problems, tmp, write_raw};
    use crate::weights::{Init, WeightSource};

    #[test]
    fn truncated_and_absurd_files_error_cleanly() {
        let (_good_dir, good) = tmp("good.safetensors");
        write_raw(&good, &[("x", Dtype::F32, vec![64], f32_bytes(&[1.0; 64]))]);
        let bytes = std::fs::read(&good).unwrap();
        for cut in [0, 4, 8, 20, bytes.len() - 1] {
            let (_p_dir, p) = tmp(&format!("cut{cut}.safetensors"));
            std::fs::write(&p, &bytes[..cut]).unwrap();
            let err = Checkpoint::load(&p).unwrap_err();
            assert!(
                matches!(err, CheckpointError::Format { .. }),
                "cut {cut}: {err}"
            );
            assert!(err.to_string().contains("not a valid safetensors"));
        }
        // header length claiming ~2^63 bytes
        let (_p_dir, p) = tmp("absurd.safetensors");
        let mut b = (u64::MAX / 2).to_le_bytes().to_vec();
        b.extend_from_slice(b"{}");
        std::fs::write(&p, &b).unwrap();
        assert!(matches!(
            Checkpoint::load(&p),
            Err(CheckpointError::Format { .. })
        ));
        // a header whose tensor claims absurd offsets
        let (_p_dir, p) = tmp("offsets.safetensors");
        let hdr = br#"{"x":{"dtype":"F32","shape":[4611686018427387904,4],"data_offsets":[0,16]}}"#;
        let mut b = (hdr.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(hdr);
        b.extend_from_slice(&[0u8; 16]);
        std::fs::write(&p, &b).unwrap();
        assert!(matches!(
            Checkpoint::load(&p),
            Err(CheckpointError::Format { .. })
        ));
        // missing file
        let (_nope_dir, nope) = tmp("nope.safetensors");
        let err = Checkpoint::load(nope).unwrap_err();
        assert!(matches!(err, CheckpointError::Io { .. }) && err.to_string().contains("nope"));
    }

    #[test]
    fn from_tensors_validates() {
        assert!(Checkpoint::from_tensors(vec![("a".into(), vec![2], vec![1.0])]).is_err());
        let ck = Checkpoint::from_tensors(vec![("a".into(), vec![2], vec![1.0, 2.0])]).unwrap();
        assert_eq!(ck.shape("a"), Some(&[2usize][..]));
        let src = WeightSource::checkpoint(ck);
        assert_eq!(
            src.root().get(&[2], "a", Init::Constant(0.0)).as_slice(),
            &[1.0, 2.0]
        );
        // a conflicting second request is recorded
        src.root().get(&[1, 2], "a", Init::Constant(0.0));
        assert!(matches!(
            &problems(src.finish(false).unwrap_err())[..],
            [LoadProblem::ConflictingRequest { .. }]
        ));
    }
}
