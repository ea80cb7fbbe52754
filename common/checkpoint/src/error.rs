//! Why a `.pth` checkpoint was refused: each error names the thing and the fix.

use std::path::PathBuf;

use crate::pickle::PickleError;

/// Errors from reading a PyTorch checkpoint or writing its safetensors conversion.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PthError {
    /// The file could not be opened or read.
    #[error("cannot read `{}`: {source} (check the path and permissions)", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not a PyTorch checkpoint at all.
    #[error(
        "`{}` is not a PyTorch checkpoint ({what}); pass the `.pth` file that `torch.save` wrote",
        path.display()
    )]
    NotPyTorch {
        /// The file.
        path: PathBuf,
        /// What it looks like instead.
        what: String,
    },
    /// The pre-1.6 (non-zip) `torch.save` format.
    #[error(
        "`{}` uses the legacy (torch < 1.6, non-zip) serialization, which this converter does not \
         read; fix: re-save it once with a current torch: `torch.save(torch.load(path, \
         map_location='cpu'), new_path)`",
        path.display()
    )]
    Legacy {
        /// The file.
        path: PathBuf,
    },
    /// A TorchScript archive (`torch.jit.save`), not a checkpoint.
    #[error(
        "`{}` is a TorchScript archive (torch.jit.save), not a checkpoint; fix: save the model's \
         `state_dict()` with `torch.save`",
        path.display()
    )]
    TorchScript {
        /// The file.
        path: PathBuf,
    },
    /// The zip container is damaged (typically a truncated download or copy).
    #[error(
        "`{}` is not a readable zip archive: {source} (truncated or corrupt; copy or download it \
         again and compare its size and checksum)",
        path.display()
    )]
    Zip {
        /// The file.
        path: PathBuf,
        /// What the zip reader found.
        #[source]
        source: zip::result::ZipError,
    },
    /// A record the format requires is absent.
    #[error(
        "`{}` has no `{record}` record (truncated or not written by torch.save; re-save it)",
        path.display()
    )]
    MissingRecord {
        /// The file.
        path: PathBuf,
        /// The record's name inside the archive.
        record: String,
    },
    /// A record is compressed; `torch.save` always stores records uncompressed.
    #[error(
        "record `{record}` of `{}` is compressed ({method}); torch.save writes uncompressed \
         records, so the archive was re-packed: fix: re-save it with torch.save, or re-pack it \
         with `zip -0`",
        path.display()
    )]
    CompressedRecord {
        /// The file.
        path: PathBuf,
        /// The record.
        record: String,
        /// Its compression method.
        method: String,
    },
    /// The archive was written on a big-endian machine.
    #[error(
        "`{}` was saved on a big-endian machine (its byteorder record says `{order}`); fix: \
         load and re-save it on a little-endian (x86/ARM) machine",
        path.display()
    )]
    ByteOrder {
        /// The file.
        path: PathBuf,
        /// The byteorder record's content.
        order: String,
    },
    /// The pickle stream is damaged or uses something `torch.save` never writes.
    #[error("`{}`: cannot read its data.pkl: {source}", path.display())]
    Pickle {
        /// The file.
        path: PathBuf,
        /// The pickle error.
        #[source]
        source: PickleError,
    },
    /// The checkpoint does not hold a dict (mmcv's `load_checkpoint` refuses that too).
    #[error(
        "`{}` holds {found}, not a dict; the official loader (mmcv `load_checkpoint`) needs a \
         state dict or a dict with a `state_dict` key: fix: save `model.state_dict()`",
        path.display()
    )]
    NotADict {
        /// The file.
        path: PathBuf,
        /// What it holds.
        found: String,
    },
    /// Entries of the state dict that are not tensors.
    #[error(
        "the state dict of `{}` holds {} entries that are not tensors: {}{}; fix: save only \
         tensors (`model.state_dict()`), under a `state_dict` key or as the whole file",
        path.display(),
        entries.len(),
        format_entries(entries),
        top_level_hint(top_level_keys)
    )]
    NonTensor {
        /// The file.
        path: PathBuf,
        /// `(name, what it is)` for each offending entry, in file order.
        entries: Vec<(String, String)>,
        /// The dict's keys when it was read as a bare state dict (no `state_dict` key), to show
        /// what the file holds instead; empty otherwise.
        top_level_keys: Vec<String>,
    },
    /// The state dict holds no tensor at all.
    #[error("the state dict of `{}` is empty: nothing to convert", path.display())]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// Two entries end up with the same name.
    #[error("`{}`: tensor name `{name}` appears twice ({how}); fix: keep one of them", path.display())]
    DuplicateName {
        /// The file.
        path: PathBuf,
        /// The name.
        name: String,
        /// How it happened.
        how: &'static str,
    },
    /// A tensor whose storage type has no f32 (or int64) conversion here.
    #[error(
        "tensor `{tensor}` of `{}` has storage type {storage} ({dtype}), which the converter does \
         not convert (only float32/float64/float16/bfloat16, and int64 buffers); fix: convert it \
         in PyTorch (`t.float()`) or drop it before saving",
        path.display()
    )]
    UnsupportedStorage {
        /// The file.
        path: PathBuf,
        /// Tensor name.
        tensor: String,
        /// The storage class, e.g. `torch.ByteStorage`.
        storage: String,
        /// The dtype it stands for, e.g. `uint8`.
        dtype: &'static str,
    },
    /// A tensor whose description or data is inconsistent.
    #[error(
        "tensor `{tensor}` of `{}` is corrupt: {reason} (re-save the checkpoint)",
        path.display()
    )]
    BadTensor {
        /// The file.
        path: PathBuf,
        /// Tensor name.
        tensor: String,
        /// What is wrong.
        reason: String,
    },
    /// Writing the safetensors file failed.
    #[error("cannot write `{}`: {source}", path.display())]
    Write {
        /// The output file.
        path: PathBuf,
        /// Error from the safetensors writer.
        #[source]
        source: safetensors::SafeTensorError,
    },
}

fn format_entries(entries: &[(String, String)]) -> String {
    const SHOWN: usize = 10;
    let mut s: Vec<String> = entries
        .iter()
        .take(SHOWN)
        .map(|(n, what)| format!("`{n}` ({what})"))
        .collect();
    if entries.len() > SHOWN {
        s.push(format!("and {} more", entries.len() - SHOWN));
    }
    s.join(", ")
}

fn top_level_hint(keys: &[String]) -> String {
    if keys.is_empty() {
        return String::new();
    }
    format!(
        " (the file has no `state_dict` key, so the whole dict was read as the state dict; its \
         keys: {})",
        keys.join(", ")
    )
}
