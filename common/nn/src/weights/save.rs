//! Writing what a construction pass resolved (the generated checkpoint of `gen-weights`).

use std::path::Path;

use safetensors::tensor::{Dtype, View};

use super::{CheckpointError, WeightSource};

impl WeightSource {
    /// Every resolved tensor as `(name, shape, values)`, sorted by name (aliases deduplicated to
    /// their canonical name for the generator).
    pub fn resolved_tensors(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        self.lock()
            .records
            .iter()
            .map(|(n, t)| (n.clone(), t.shape.clone(), t.data.to_vec()))
            .collect()
    }

    /// Writes every resolved tensor (f32) to a safetensors file — for the generator this is the
    /// generated checkpoint (`gen-weights`). Call after building the model.
    pub fn save_safetensors(&self, path: impl AsRef<Path>) -> Result<(), CheckpointError> {
        let path = path.as_ref();
        let st = self.lock();
        let views: Vec<(String, F32View)> = st
            .records
            .iter()
            .map(|(n, t)| {
                let bytes = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
                (
                    n.clone(),
                    F32View {
                        shape: t.shape.clone(),
                        bytes,
                    },
                )
            })
            .collect();
        safetensors::tensor::serialize_to_file(views, None, path).map_err(|source| {
            CheckpointError::Write {
                path: path.to_path_buf(),
                source,
            }
        })
    }
}

/// An f32 tensor serialised for safetensors.
struct F32View {
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl View for F32View {
    fn dtype(&self) -> Dtype {
        Dtype::F32
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        std::borrow::Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}
#[cfg(test)]
mod tests {
    use crate::weights::test_files::tmp;
    use crate::weights::{Checkpoint, Init, WeightSource};

    #[test]
    fn save_and_reload_roundtrip_with_alias() {
        let src = WeightSource::generator(42);
        let head = src.root().pp("head");
        head.alias("ego_anchor_encoder", "det_anchor_encoder");
        let det = head
            .pp("det_anchor_encoder")
            .get(&[3, 2], "weight", Init::linear(2));
        let ego = head
            .pp("ego_anchor_encoder")
            .get(&[3, 2], "weight", Init::linear(2));
        assert_eq!(det, ego);
        let vals = head.get(&[2], "anchor", Init::Values(vec![7.0, 8.0]));
        assert_eq!(vals.as_slice(), &[7.0, 8.0]);
        let rep = src.finish(false).unwrap();
        assert_eq!((rep.tensors, rep.generated), (2, true));
        let (_path_dir, path) = tmp("gen.safetensors");
        src.save_safetensors(&path).unwrap();

        // Reload: only the canonical name is stored; the alias resolves to it.
        let ck = Checkpoint::load(&path).unwrap();
        assert_eq!(
            ck.names(),
            vec!["head.anchor", "head.det_anchor_encoder.weight"]
        );
        let src2 = WeightSource::checkpoint(ck);
        let head2 = src2.root().pp("head");
        head2.alias("ego_anchor_encoder", "det_anchor_encoder");
        let ego2 = head2
            .pp("ego_anchor_encoder")
            .get(&[3, 2], "weight", Init::linear(2));
        let det2 = head2
            .pp("det_anchor_encoder")
            .get(&[3, 2], "weight", Init::linear(2));
        assert_eq!(ego2, det);
        assert_eq!(det2, det);
        head2.get(&[2], "anchor", Init::Constant(0.0));
        src2.finish(false).unwrap();
    }
}
