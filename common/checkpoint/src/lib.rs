//! Reads PyTorch checkpoints (`.pth`, as `torch.save` writes them) without Python, and writes
//! their state dict as safetensors: the library behind `aligndrive convert`.
//!
//! # What is read
//! The zip format `torch.save` has written by default since torch 1.6 (a zip of stored records:
//! `data.pkl`, a pickle stream, plus one `data/<key>` record per tensor storage). The pickle is
//! read by a small non-executing VM ([`pickle`]), and the state dict is selected as the official
//! loader (mmcv's `load_checkpoint`) selects it: the `state_dict` key if present, else the whole
//! dict; one leading `module.` (DataParallel) is stripped from every name. Other top-level keys
//! (`meta`, `optimizer`, ...) are parsed but not converted.
//!
//! # Conversion
//! Names are kept. float32/float64/float16/bfloat16 tensors become f32 (f64 is rounded to
//! nearest; f16 and bf16 are exact in f32); int64 tensors (BatchNorm's `num_batches_tracked`) are
//! kept as int64, since the official state dict has them and the strict loader accepts and
//! ignores exactly those. Views are materialised: storage offset and strides are honoured, so a
//! transposed or sliced tensor is written as the contiguous tensor PyTorch would show.
//!
//! # What is refused
//! Every refusal is a [`PthError`] naming the thing and the fix: the legacy non-zip format
//! (torch < 1.6), TorchScript archives, truncated or corrupt zips, missing records, compressed
//! records, big-endian archives, pickle opcodes `torch.save` never writes, a checkpoint that is
//! not a dict, non-tensor entries in the state dict, other storage types (uint8, int32, bool,
//! complex, quantized, sparse), views reaching outside their storage, storage records whose size
//! disagrees with their declaration, and names that occur twice (also after stripping
//! `module.`). Hostile sizes and nesting yield errors, never a panic or an out-of-memory abort.
#![deny(missing_docs)]

mod archive;
mod error;
pub mod pickle;
mod safetensors_out;
mod state_dict;
#[cfg(feature = "pth-writer")]
pub mod writer;

use std::path::Path;

pub use error::PthError;

/// Where the state dict was found in the checkpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// Under the `state_dict` key (mmcv's `save_checkpoint`: `{'meta', 'state_dict', ...}`).
    StateDictKey,
    /// The whole file is the state dict (`torch.save(model.state_dict(), path)`).
    Bare,
}

/// The dtype of a tensor's storage in the checkpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SourceDtype {
    /// float32.
    F32,
    /// float64 (converted to f32, rounded to nearest).
    F64,
    /// float16 (exact in f32).
    F16,
    /// bfloat16 (exact in f32).
    BF16,
    /// int64 (kept).
    I64,
}

impl SourceDtype {
    /// Bytes per element in the storage.
    pub fn size(self) -> usize {
        match self {
            Self::F16 | Self::BF16 => 2,
            Self::F32 => 4,
            Self::F64 | Self::I64 => 8,
        }
    }

    /// The torch name (`float16`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "float32",
            Self::F64 => "float64",
            Self::F16 => "float16",
            Self::BF16 => "bfloat16",
            Self::I64 => "int64",
        }
    }
}

/// A converted tensor's values, row-major and contiguous.
#[derive(Clone, Debug, PartialEq)]
pub enum TensorData {
    /// Any float source, as f32.
    F32(Vec<f32>),
    /// An int64 source, unchanged.
    I64(Vec<i64>),
}

impl TensorData {
    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            Self::F32(v) => v.len(),
            Self::I64(v) => v.len(),
        }
    }

    /// `true` when the tensor has no element.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One tensor of the state dict, converted.
#[derive(Clone, Debug, PartialEq)]
pub struct NamedTensor {
    /// The name (after stripping a leading `module.`).
    pub name: String,
    /// Dimensions, outermost first (empty for a 0-d tensor).
    pub shape: Vec<usize>,
    /// The dtype it had in the checkpoint.
    pub source_dtype: SourceDtype,
    /// The values.
    pub data: TensorData,
}

/// The converted state dict of a `.pth` checkpoint.
#[derive(Clone, Debug, PartialEq)]
pub struct TorchCheckpoint {
    /// Every tensor, in the checkpoint's order.
    pub tensors: Vec<NamedTensor>,
    /// Where the state dict was found.
    pub layout: Layout,
    /// The other top-level keys (e.g. `meta`, `optimizer`), not converted; empty for
    /// [`Layout::Bare`].
    pub other_keys: Vec<String>,
    /// How many names had a leading `module.` stripped.
    pub stripped_module_prefix: usize,
}

impl TorchCheckpoint {
    /// Number of tensors of each source dtype, in a fixed order (f32, f64, f16, bf16, i64),
    /// omitting dtypes that do not occur.
    pub fn dtype_counts(&self) -> Vec<(SourceDtype, usize)> {
        [
            SourceDtype::F32,
            SourceDtype::F64,
            SourceDtype::F16,
            SourceDtype::BF16,
            SourceDtype::I64,
        ]
        .into_iter()
        .map(|d| {
            (
                d,
                self.tensors.iter().filter(|t| t.source_dtype == d).count(),
            )
        })
        .filter(|&(_, n)| n > 0)
        .collect()
    }

    /// Total number of scalar values.
    pub fn numel(&self) -> usize {
        self.tensors.iter().map(|t| t.data.len()).sum()
    }
}

/// Reads the state dict of the PyTorch checkpoint at `path` (see the crate docs for what is
/// accepted, converted and refused).
pub fn read_pth(path: impl AsRef<Path>) -> Result<TorchCheckpoint, PthError> {
    let mut archive = archive::Archive::open(path.as_ref())?;
    state_dict::read(&mut archive)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;
    use std::path::PathBuf;

    fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/fixtures/pth")
            .join(name)
    }

    /// `name` in a fresh temporary directory, removed when the returned guard drops.
    fn tmp(name: &str) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::Builder::new()
            .prefix("aligndrive-ckpt-")
            .tempdir()
            .unwrap();
        let path = dir.path().join(name);
        (dir, path)
    }

    /// The companion safetensors file the fixture script wrote: name -> (shape, data).
    fn companion(name: &str) -> BTreeMap<String, (Vec<usize>, TensorData)> {
        let bytes = std::fs::read(fixture(&format!("{name}.safetensors"))).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        st.iter()
            .map(|(n, v)| {
                let data = match v.dtype() {
                    safetensors::Dtype::F32 => TensorData::F32(
                        v.data()
                            .chunks_exact(4)
                            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                            .collect(),
                    ),
                    safetensors::Dtype::I64 => TensorData::I64(
                        v.data()
                            .chunks_exact(8)
                            .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                            .collect(),
                    ),
                    d => panic!("{n}: {d:?}"),
                };
                (n.to_string(), (v.shape().to_vec(), data))
            })
            .collect()
    }

    /// Names, shapes and values (bit-exact) equal the companion written by torch's side.
    fn assert_matches_companion(ck: &TorchCheckpoint, name: &str) {
        let want = companion(name);
        let got: BTreeMap<String, (Vec<usize>, TensorData)> = ck
            .tensors
            .iter()
            .map(|t| (t.name.clone(), (t.shape.clone(), t.data.clone())))
            .collect();
        assert_eq!(
            got.keys().collect::<Vec<_>>(),
            want.keys().collect::<Vec<_>>(),
            "{name}"
        );
        for (n, (shape, data)) in &want {
            let (gs, gd) = &got[n];
            assert_eq!(gs, shape, "{name}: {n}");
            match (gd, data) {
                (TensorData::F32(a), TensorData::F32(b)) => {
                    let a: Vec<u32> = a.iter().map(|x| x.to_bits()).collect();
                    let b: Vec<u32> = b.iter().map(|x| x.to_bits()).collect();
                    assert_eq!(a, b, "{name}: {n}");
                }
                (a, b) => assert_eq!(a, b, "{name}: {n}"),
            }
        }
    }

    #[test]
    fn mmcv_checkpoint_with_meta_and_optimizer() {
        let ck = read_pth(fixture("tiny_mmcv.pth")).unwrap();
        assert_matches_companion(&ck, "tiny_mmcv");
        assert_eq!(ck.layout, Layout::StateDictKey);
        assert_eq!(ck.other_keys, ["meta", "optimizer"]);
        assert_eq!(ck.stripped_module_prefix, 0);
        // file order is kept
        let names: Vec<&str> = ck.tensors.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(&names[..3], ["fc.weight", "fc.bias", "bn.weight"]);
        let nbt = ck
            .tensors
            .iter()
            .find(|t| t.name == "bn.num_batches_tracked")
            .unwrap();
        assert_eq!(nbt.shape, Vec::<usize>::new());
        assert_eq!(nbt.data, TensorData::I64(vec![1234]));
        assert_eq!(
            ck.dtype_counts(),
            [(SourceDtype::F32, 8), (SourceDtype::I64, 1)]
        );
    }

    #[test]
    fn bare_module_prefixed_and_half_precision_checkpoints() {
        let bare = read_pth(fixture("bare.pth")).unwrap();
        assert_matches_companion(&bare, "bare");
        assert_eq!((bare.layout, bare.other_keys.len()), (Layout::Bare, 0));
        assert!(bare.dtype_counts().contains(&(SourceDtype::F64, 1)));

        let dp = read_pth(fixture("module_prefix.pth")).unwrap();
        assert_matches_companion(&dp, "module_prefix");
        assert_eq!(dp.stripped_module_prefix, dp.tensors.len());

        let h = read_pth(fixture("fp16.pth")).unwrap();
        assert_matches_companion(&h, "fp16");
        assert_eq!(
            h.dtype_counts(),
            [(SourceDtype::F16, 9), (SourceDtype::I64, 1)]
        );
        let b = read_pth(fixture("bf16.pth")).unwrap();
        assert_matches_companion(&b, "bf16");
        assert_eq!(
            b.dtype_counts(),
            [(SourceDtype::BF16, 8), (SourceDtype::I64, 1)]
        );
    }

    #[test]
    fn protocol_4_and_parameters() {
        let ck = read_pth(fixture("protocol4_params.pth")).unwrap();
        assert_matches_companion(&ck, "protocol4_params");
        assert!(
            ck.tensors
                .iter()
                .any(|t| t.name == "param" && t.shape == [2, 2])
        );
    }

    #[test]
    fn strided_views_are_materialised() {
        let ck = read_pth(fixture("views.pth")).unwrap();
        assert_matches_companion(&ck, "views");
        let t = ck.tensors.iter().find(|t| t.name == "transposed").unwrap();
        assert_eq!(t.shape, [6, 4]);
        let TensorData::F32(v) = &t.data else {
            panic!()
        };
        assert_eq!(v[1], 6.0 / 7.0); // base[1][0]
    }

    #[test]
    fn non_tensor_entries_are_named() {
        let err = read_pth(fixture("non_tensor.pth")).unwrap_err();
        let PthError::NonTensor { entries, .. } = &err else {
            panic!("{err}")
        };
        assert_eq!(
            entries,
            &[
                ("step".to_string(), "the int 5".to_string()),
                ("names".to_string(), "a list of 2".to_string())
            ]
        );
        let msg = err.to_string();
        assert!(
            msg.contains("`step` (the int 5)") && msg.contains("state_dict()"),
            "{msg}"
        );
    }

    #[test]
    fn unsupported_formats_and_types_are_refused() {
        let err = read_pth(fixture("uint8.pth")).unwrap_err();
        assert!(
            matches!(&err, PthError::UnsupportedStorage { tensor, storage, dtype, .. }
                if tensor == "mask" && storage == "torch.ByteStorage" && *dtype == "uint8"),
            "{err}"
        );
        let err = read_pth(fixture("legacy.pth")).unwrap_err();
        assert!(matches!(err, PthError::Legacy { .. }), "{err}");
        assert!(err.to_string().contains("torch.save(torch.load("), "{err}");
        let err = read_pth(fixture("big_endian.pth")).unwrap_err();
        assert!(
            matches!(&err, PthError::ByteOrder { order, .. } if order == "big"),
            "{err}"
        );
        // a safetensors file given by mistake
        let err = read_pth(fixture("bare.safetensors")).unwrap_err();
        assert!(err.to_string().contains("safetensors file"), "{err}");
        let err = read_pth(fixture("deflated.pth")).unwrap_err();
        assert!(
            matches!(&err, PthError::CompressedRecord { record, .. } if record == "bare/byteorder"),
            "{err}"
        );
        assert!(
            err.to_string().contains("(deflate)") && err.to_string().contains("zip -0"),
            "{err}"
        );
        let err = read_pth(fixture("torchscript.pth")).unwrap_err();
        assert!(matches!(err, PthError::TorchScript { .. }), "{err}");
        let err = read_pth(fixture("duplicate.pth")).unwrap_err();
        assert!(
            matches!(&err, PthError::DuplicateName { name, .. } if name == "fc.bias"),
            "{err}"
        );
        let err = read_pth(fixture("absent.pth")).unwrap_err();
        assert!(matches!(err, PthError::Io { .. }), "{err}");
    }

    #[test]
    fn truncated_files_error_cleanly() {
        let bytes = std::fs::read(fixture("tiny_mmcv.pth")).unwrap();
        for cut in [
            0,
            3,
            10,
            100,
            bytes.len() / 2,
            bytes.len() - 30,
            bytes.len() - 1,
        ] {
            let (_p_dir, p) = tmp(&format!("cut{cut}.pth"));
            std::fs::write(&p, &bytes[..cut]).unwrap();
            let err = read_pth(&p).unwrap_err();
            let msg = err.to_string();
            assert!(
                matches!(err, PthError::Zip { .. } | PthError::NotPyTorch { .. }),
                "cut {cut}: {msg}"
            );
            if cut >= 10 {
                assert!(msg.contains("truncated or corrupt"), "cut {cut}: {msg}");
            }
        }
    }

    /// Copies `src` without the records for which `drop` is true, or with `edit` applied.
    fn rezip(src: &Path, dst: &Path, drop: impl Fn(&str) -> bool) {
        let mut zin = zip::ZipArchive::new(std::fs::File::open(src).unwrap()).unwrap();
        let mut zout = zip::ZipWriter::new(std::fs::File::create(dst).unwrap());
        for i in 0..zin.len() {
            let f = zin.by_index_raw(i).unwrap();
            if !drop(f.name().unwrap().as_ref()) {
                zout.raw_copy_file(f).unwrap();
            }
        }
        zout.finish().unwrap();
    }

    #[test]
    fn missing_records_are_named() {
        let (_p_dir, p) = tmp("no_storage.pth");
        rezip(&fixture("tiny_mmcv.pth"), &p, |n| n == "tiny_mmcv/data/3");
        let err = read_pth(&p).unwrap_err();
        assert!(
            matches!(&err, PthError::MissingRecord { record, .. } if record == "tiny_mmcv/data/3"),
            "{err}"
        );
        let (_p_dir, p) = tmp("no_pickle.pth");
        rezip(&fixture("tiny_mmcv.pth"), &p, |n| n.ends_with("data.pkl"));
        let err = read_pth(&p).unwrap_err();
        assert!(err.to_string().contains("data.pkl"), "{err}");
    }

    #[test]
    fn written_safetensors_round_trips() {
        let ck = read_pth(fixture("views.pth")).unwrap();
        let (_out_dir, out) = tmp("views.safetensors");
        ck.write_safetensors(&out).unwrap();
        let bytes = std::fs::read(&out).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let want = std::fs::read(fixture("views.safetensors")).unwrap();
        let want = safetensors::SafeTensors::deserialize(&want).unwrap();
        assert_eq!(st.len(), want.len());
        for (n, v) in want.iter() {
            let g = st.tensor(n).unwrap();
            assert_eq!(
                (g.dtype(), g.shape(), g.data()),
                (v.dtype(), v.shape(), v.data()),
                "{n}"
            );
        }
    }

    #[cfg(feature = "pth-writer")]
    #[test]
    fn writer_output_reads_back() {
        use writer::{PthTensor, PthValues, Wrap, write_pth};
        let ts = vec![
            PthTensor {
                name: "a.weight".into(),
                shape: vec![2, 3],
                values: PthValues::F32(vec![1.0, -2.0, 3.5, 0.0, 1e-3, 7.0]),
            },
            PthTensor {
                name: "a.h".into(),
                shape: vec![2],
                values: PthValues::F16(vec![0.5, 65504.0]),
            },
            PthTensor {
                name: "bn.num_batches_tracked".into(),
                shape: vec![],
                values: PthValues::I64(vec![300]),
            },
            PthTensor {
                name: "big".into(),
                shape: vec![300],
                values: PthValues::F32((0..300).map(|i| i as f32).collect()),
            },
        ];
        for wrap in [Wrap::StateDictKey, Wrap::Bare] {
            let (_p_dir, p) = tmp(&format!("written-{wrap:?}.pth"));
            write_pth(&p, &ts, wrap).unwrap();
            let ck = read_pth(&p).unwrap();
            let want_layout = match wrap {
                Wrap::StateDictKey => Layout::StateDictKey,
                Wrap::Bare => Layout::Bare,
            };
            assert_eq!(ck.layout, want_layout);
            assert_eq!(ck.tensors.len(), 4);
            assert_eq!(
                ck.tensors[0].data,
                TensorData::F32(vec![1.0, -2.0, 3.5, 0.0, 1e-3, 7.0])
            );
            assert_eq!(ck.tensors[1].source_dtype, SourceDtype::F16);
            assert_eq!(ck.tensors[1].data, TensorData::F32(vec![0.5, 65504.0]));
            assert_eq!(ck.tensors[2].data, TensorData::I64(vec![300]));
            assert_eq!(ck.tensors[3].shape, [300]);
        }
        let bad = [PthTensor {
            name: "x".into(),
            shape: vec![3],
            values: PthValues::F32(vec![1.0]),
        }];
        let (_bad_dir, bad_path) = tmp("bad.pth");
        assert!(write_pth(&bad_path, &bad, Wrap::Bare).is_err());
    }
}
