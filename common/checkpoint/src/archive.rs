//! The zip container `torch.save` writes (default since torch 1.6): which format a file is, where
//! its `data.pkl` and storage records are, and reading a record within the file's bounds.
//!
//! Layout (torch's `PyTorchStreamWriter`): every record lives under one top folder named after
//! the file (`<top>/data.pkl`, `<top>/data/<key>` for each storage, `<top>/byteorder`,
//! `<top>/version`, ...), stored uncompressed.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use zip::{CompressionMethod, ZipArchive};

use crate::PthError;

/// Largest `data.pkl` accepted: the released AlignDrive checkpoint's is a few hundred KB.
const MAX_PICKLE_BYTES: u64 = 256 * 1024 * 1024;

/// Zip local-file magic, the first bytes of every `torch.save` zip archive.
const ZIP_MAGIC: &[u8] = b"PK\x03\x04";

/// An opened `torch.save` zip archive.
pub(crate) struct Archive {
    path: PathBuf,
    zip: ZipArchive<BufReader<File>>,
    /// The top folder, with its trailing `/`.
    top: String,
    file_len: u64,
}

/// Refuses anything but the zip format, naming what the file is instead.
fn check_magic(path: &Path, file: &mut File) -> Result<(), PthError> {
    let mut head = [0u8; 512];
    let mut n = 0;
    while n < head.len() {
        match file.read(&mut head[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(source) => {
                return Err(PthError::Io {
                    path: path.into(),
                    source,
                });
            }
        }
    }
    let head = &head[..n];
    if head.starts_with(ZIP_MAGIC) {
        return Ok(());
    }
    // Legacy: a pickled magic number (protocol 2 `PROTO 2, LONG1 10 bytes`) or the even older tar.
    let legacy_pickle = head.starts_with(&[0x80, 0x02, 0x8a, 0x0a]);
    let legacy_tar = head.len() >= 262 && &head[257..262] == b"ustar";
    if legacy_pickle || legacy_tar {
        return Err(PthError::Legacy { path: path.into() });
    }
    let what = if head.is_empty() {
        "the file is empty".to_string()
    } else if head.starts_with(b"PK") {
        "a zip whose first record is not a file record".to_string()
    } else if head.len() >= 8 && head[8..].starts_with(b"{") {
        "it looks like a safetensors file: no conversion needed".to_string()
    } else {
        format!("it starts with bytes {:02x?}", &head[..head.len().min(8)])
    };
    Err(PthError::NotPyTorch {
        path: path.into(),
        what,
    })
}

/// A compression method's usual name (the codecs are not compiled in, so most show as numbers).
fn method_name(m: CompressionMethod) -> String {
    match format!("{m:?}").as_str() {
        "Unsupported(8)" | "Deflated" => "deflate".into(),
        "Unsupported(9)" | "Deflate64" => "deflate64".into(),
        "Unsupported(12)" | "Bzip2" => "bzip2".into(),
        "Unsupported(14)" | "Lzma" => "lzma".into(),
        "Unsupported(93)" | "Zstd" => "zstd".into(),
        other => format!("zip method {other}"),
    }
}

impl Archive {
    /// Opens `path`, checks it is a `torch.save` zip archive and finds its top folder.
    pub(crate) fn open(path: &Path) -> Result<Self, PthError> {
        let io = |source| PthError::Io {
            path: path.into(),
            source,
        };
        let mut file = File::open(path).map_err(io)?;
        let file_len = file.metadata().map_err(io)?.len();
        check_magic(path, &mut file)?;
        let zip_err = |source| PthError::Zip {
            path: path.into(),
            source,
        };
        let zip = ZipArchive::new(BufReader::new(file)).map_err(zip_err)?;
        let names: Vec<String> = zip
            .file_names()
            .map(|n| n.map(|n| n.into_owned()))
            .collect::<Result<_, _>>()
            .map_err(zip_err)?;
        // TorchScript archives also hold a data.pkl (the module's attributes): recognise them
        // first.
        if names
            .iter()
            .any(|n| n.ends_with("/constants.pkl") || n.contains("/code/"))
        {
            return Err(PthError::TorchScript { path: path.into() });
        }
        let tops: Vec<&str> = names
            .iter()
            .filter_map(|n| n.strip_suffix("data.pkl"))
            .filter(|t| t.ends_with('/') && t.matches('/').count() == 1)
            .collect();
        let top = match tops.as_slice() {
            [t] => t.to_string(),
            [] => {
                return Err(PthError::MissingRecord {
                    path: path.into(),
                    record: "<top>/data.pkl".into(),
                });
            }
            _ => {
                return Err(PthError::NotPyTorch {
                    path: path.into(),
                    what: format!("a zip with {} data.pkl records", tops.len()),
                });
            }
        };
        Ok(Self {
            path: path.into(),
            zip,
            top,
            file_len,
        })
    }

    /// The file, for messages.
    pub(crate) fn path(&self) -> &Path {
        &self.path
    }

    /// Whether the record `<top>/<name>` exists.
    fn has(&self, name: &str) -> bool {
        self.zip
            .index_for_name(&format!("{}{name}", self.top))
            .is_some()
    }

    /// Reads record `<top>/<name>` (at most `limit` bytes), refusing compressed records and sizes
    /// the file cannot hold. `None` if there is no such record.
    pub(crate) fn read(&mut self, name: &str, limit: u64) -> Result<Option<Vec<u8>>, PthError> {
        let record = format!("{}{name}", self.top);
        if !self.has(name) {
            return Ok(None);
        }
        let path = self.path.clone();
        let file_len = self.file_len;
        let mut entry = self.zip.by_name(&record).map_err(|source| PthError::Zip {
            path: path.clone(),
            source,
        })?;
        if entry.compression() != CompressionMethod::Stored {
            return Err(PthError::CompressedRecord {
                path,
                record,
                method: method_name(entry.compression()),
            });
        }
        let size = entry.size();
        if size > file_len || size > limit {
            return Err(PthError::BadTensor {
                path,
                tensor: record,
                reason: format!(
                    "the record claims {size} bytes, more than the file ({file_len} bytes) or \
                     the limit ({limit} bytes) allows"
                ),
            });
        }
        // `size <= file_len`, so this allocation is bounded by the file on disk.
        let mut buf = Vec::with_capacity(size as usize);
        entry
            .read_to_end(&mut buf)
            .map_err(|source| PthError::Zip {
                path: path.clone(),
                source: source.into(),
            })?;
        if buf.len() as u64 != size {
            return Err(PthError::BadTensor {
                path,
                tensor: record,
                reason: format!(
                    "the record holds {} bytes, its header says {size}",
                    buf.len()
                ),
            });
        }
        Ok(Some(buf))
    }

    /// The pickle stream `data.pkl`.
    pub(crate) fn pickle(&mut self) -> Result<Vec<u8>, PthError> {
        self.read("data.pkl", MAX_PICKLE_BYTES)?
            .ok_or_else(|| PthError::MissingRecord {
                path: self.path.clone(),
                record: format!("{}data.pkl", self.top),
            })
    }

    /// Refuses big-endian archives. Archives without a `byteorder` record predate it and were
    /// written little-endian (torch added the record for the big-endian hosts).
    pub(crate) fn check_byte_order(&mut self) -> Result<(), PthError> {
        match self.read("byteorder", 64)? {
            None => Ok(()),
            Some(b) if b == b"little" => Ok(()),
            Some(b) => Err(PthError::ByteOrder {
                path: self.path.clone(),
                order: String::from_utf8_lossy(&b).into_owned(),
            }),
        }
    }

    /// Storage record `data/<key>` (bytes), or a [`PthError::MissingRecord`].
    pub(crate) fn storage(&mut self, key: &str) -> Result<Vec<u8>, PthError> {
        let name = format!("data/{key}");
        self.read(&name, u64::MAX)?
            .ok_or_else(|| PthError::MissingRecord {
                path: self.path.clone(),
                record: format!("{}{name}", self.top),
            })
    }
}
