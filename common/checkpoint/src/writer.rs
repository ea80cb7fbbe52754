//! A minimal `.pth` writer (feature `pth-writer`, for tests): writes a state dict of contiguous
//! tensors the way `torch.save` lays it out (a zip of stored records with a protocol-2 pickle that
//! rebuilds each tensor with `torch._utils._rebuild_tensor_v2` from a persistent storage id), so
//! the converter's end-to-end test can build a checkpoint for whatever tensor set the current
//! model requests, without torch. `torch.load` reads its output (checked against torch 2.15 when
//! it was written); the reader's own tests use files written by `torch.save` itself.

use std::io::Write;
use std::path::Path;

use zip::CompressionMethod;
use zip::write::{SimpleFileOptions, ZipWriter};

/// The values of one tensor to write.
#[derive(Clone, Debug, PartialEq)]
pub enum PthValues {
    /// Stored as float32.
    F32(Vec<f32>),
    /// Stored as float16 (rounded to nearest from these f32 values).
    F16(Vec<f32>),
    /// Stored as int64.
    I64(Vec<i64>),
}

/// One named tensor to write.
#[derive(Clone, Debug, PartialEq)]
pub struct PthTensor {
    /// State-dict name.
    pub name: String,
    /// Dimensions (empty for 0-d).
    pub shape: Vec<usize>,
    /// Values, row-major; their count must equal the product of `shape`.
    pub values: PthValues,
}

/// Where the state dict goes in the file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Wrap {
    /// `{'meta': {...}, 'state_dict': OrderedDict(...)}` as mmcv's `save_checkpoint` writes.
    StateDictKey,
    /// The bare `OrderedDict`.
    Bare,
}

/// Protocol-2 pickle opcodes used here.
mod op {
    pub const PROTO: u8 = 0x80;
    pub const EMPTY_DICT: u8 = b'}';
    pub const EMPTY_TUPLE: u8 = b')';
    pub const MARK: u8 = b'(';
    pub const TUPLE: u8 = b't';
    pub const SETITEM: u8 = b's';
    pub const SETITEMS: u8 = b'u';
    pub const BINUNICODE: u8 = b'X';
    pub const BININT1: u8 = b'K';
    pub const BININT: u8 = b'J';
    pub const LONG1: u8 = 0x8a;
    pub const NEWFALSE: u8 = 0x89;
    pub const GLOBAL: u8 = b'c';
    pub const REDUCE: u8 = b'R';
    pub const BINPERSID: u8 = b'Q';
    pub const STOP: u8 = b'.';
}

struct Pickler(Vec<u8>);

impl Pickler {
    fn str(&mut self, s: &str) {
        self.0.push(op::BINUNICODE);
        self.0.extend((s.len() as u32).to_le_bytes());
        self.0.extend(s.as_bytes());
    }

    fn int(&mut self, v: usize) {
        if let Ok(b) = u8::try_from(v) {
            self.0.extend([op::BININT1, b]);
        } else if let Ok(i) = i32::try_from(v) {
            self.0.push(op::BININT);
            self.0.extend(i.to_le_bytes());
        } else {
            self.0.extend([op::LONG1, 8]);
            self.0.extend((v as i64).to_le_bytes());
        }
    }

    fn global(&mut self, module: &str, name: &str) {
        self.0.push(op::GLOBAL);
        self.0.extend(format!("{module}\n{name}\n").as_bytes());
    }

    fn int_tuple(&mut self, v: &[usize]) {
        self.0.push(op::MARK);
        for &x in v {
            self.int(x);
        }
        self.0.push(op::TUPLE);
    }

    fn empty_ordered_dict(&mut self) {
        self.global("collections", "OrderedDict");
        self.0.extend([op::EMPTY_TUPLE, op::REDUCE]);
    }

    fn tensor(&mut self, key: usize, storage: &str, shape: &[usize]) {
        let numel: usize = shape.iter().product();
        let mut strides = vec![1usize; shape.len()];
        for d in (0..shape.len().saturating_sub(1)).rev() {
            strides[d] = strides[d + 1] * shape[d + 1].max(1);
        }
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.0.extend([op::MARK, op::MARK]);
        self.str("storage");
        self.global("torch", storage);
        self.str(&key.to_string());
        self.str("cpu");
        self.int(numel);
        self.0.extend([op::TUPLE, op::BINPERSID]);
        self.int(0);
        self.int_tuple(shape);
        self.int_tuple(&strides);
        self.0.push(op::NEWFALSE);
        self.empty_ordered_dict();
        self.0.extend([op::TUPLE, op::REDUCE]);
    }
}

fn invalid(msg: String) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::InvalidInput, msg)
}

/// Writes `tensors` as a `.pth` file at `path` (record folder `archive/`).
pub fn write_pth(path: &Path, tensors: &[PthTensor], wrap: Wrap) -> std::io::Result<()> {
    let mut p = Pickler(vec![op::PROTO, 2]);
    if wrap == Wrap::StateDictKey {
        p.0.extend([op::EMPTY_DICT, op::MARK]);
        p.str("meta");
        p.0.push(op::EMPTY_DICT);
        p.str("mmcv_version");
        p.str("1.7.2");
        p.0.push(op::SETITEM);
        p.str("state_dict");
    }
    p.empty_ordered_dict();
    p.0.push(op::MARK);
    let mut storages = Vec::with_capacity(tensors.len());
    for (key, t) in tensors.iter().enumerate() {
        let numel: usize = t.shape.iter().product();
        let (class, bytes, n): (&str, Vec<u8>, usize) = match &t.values {
            PthValues::F32(v) => (
                "FloatStorage",
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                v.len(),
            ),
            PthValues::F16(v) => (
                "HalfStorage",
                v.iter()
                    .flat_map(|x| half::f16::from_f32(*x).to_le_bytes())
                    .collect(),
                v.len(),
            ),
            PthValues::I64(v) => (
                "LongStorage",
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                v.len(),
            ),
        };
        if n != numel {
            return Err(invalid(format!(
                "tensor `{}`: shape {:?} needs {numel} values, got {n}",
                t.name, t.shape
            )));
        }
        p.str(&t.name);
        p.tensor(key, class, &t.shape);
        storages.push(bytes);
    }
    p.0.push(op::SETITEMS);
    if wrap == Wrap::StateDictKey {
        p.0.push(op::SETITEMS);
    }
    p.0.push(op::STOP);

    let file = std::fs::File::create(path)?;
    let mut zip = ZipWriter::new(file);
    let opts = SimpleFileOptions::default()
        .compression_method(CompressionMethod::Stored)
        .large_file(true);
    let record = |zip: &mut ZipWriter<std::fs::File>, name: &str, data: &[u8]| {
        zip.start_file(format!("archive/{name}"), opts)
            .map_err(std::io::Error::other)?;
        zip.write_all(data)
    };
    record(&mut zip, "data.pkl", &p.0)?;
    record(&mut zip, "byteorder", b"little")?;
    for (key, bytes) in storages.iter().enumerate() {
        record(&mut zip, &format!("data/{key}"), bytes)?;
    }
    record(&mut zip, "version", b"3\n")?;
    zip.finish().map_err(std::io::Error::other)?;
    Ok(())
}
