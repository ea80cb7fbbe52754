//! From the unpickled objects to named tensors: which dict is the state dict (mmcv's
//! `load_checkpoint` rules), how each tensor is described (`torch._utils._rebuild_tensor_v2`) and
//! how its values are gathered from its storage (offset and strides honoured) and converted.
//!
//! The official loader is `mmcv.runner.load_checkpoint(model, path, map_location='cpu',
//! strict=...)` (official `leaderboard/team_code/aligndrive_b2d_agent.py`, `setup`). mmcv takes
//! `ckpt['state_dict']` if that key exists, else the whole dict, and then strips a leading
//! `module.` from every key (its default `revise_keys=[(r'^module\.', '')]`). Nothing else (no
//! `model` key, no other prefixes) is accepted by it, so nothing else is accepted here.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use crate::archive::Archive;
use crate::pickle::{Id, Obj, Pickle};
use crate::{Layout, NamedTensor, PthError, SourceDtype, TensorData};

/// Most dimensions a tensor may have (torch's own limit is 64).
const MAX_DIMS: usize = 64;

/// An expanded view (stride 0) may hold more elements than its storage; beyond this many it is
/// refused rather than materialised (hostile sizes must not exhaust memory).
const MAX_EXPANDED_NUMEL: usize = 1 << 26;

/// How one tensor is laid out in its storage.
struct TensorRef {
    storage_key: String,
    storage_class: String,
    storage_numel: usize,
    offset: usize,
    shape: Vec<usize>,
    strides: Vec<usize>,
}

/// The dtype a storage class stands for, or its name when unsupported.
fn storage_dtype(class: &str) -> Result<SourceDtype, &'static str> {
    Ok(match class {
        "FloatStorage" => SourceDtype::F32,
        "DoubleStorage" => SourceDtype::F64,
        "HalfStorage" => SourceDtype::F16,
        "BFloat16Storage" => SourceDtype::BF16,
        "LongStorage" => SourceDtype::I64,
        "ByteStorage" => return Err("uint8"),
        "CharStorage" => return Err("int8"),
        "ShortStorage" => return Err("int16"),
        "IntStorage" => return Err("int32"),
        "BoolStorage" => return Err("bool"),
        "ComplexFloatStorage" => return Err("complex64"),
        "ComplexDoubleStorage" => return Err("complex128"),
        "QInt8Storage" | "QUInt8Storage" | "QInt32Storage" | "QUInt4x2Storage"
        | "QUInt2x4Storage" => return Err("quantized"),
        _ => return Err("unknown dtype"),
    })
}

/// Interprets a tensor entry; `Err(what)` describes why it is not a plain tensor.
fn tensor_ref(pk: &Pickle, id: Id) -> Result<TensorRef, String> {
    let Obj::Call { callable, args, .. } = pk.get(id) else {
        return Err(pk.describe(id));
    };
    let args = pk.seq(*args).unwrap_or(&[]);
    match pk.global(*callable) {
        Some(("torch._utils", "_rebuild_tensor_v2")) => rebuild_v2(pk, args),
        // nn.Parameter: (tensor, requires_grad, hooks[, state])
        Some(("torch._utils", "_rebuild_parameter" | "_rebuild_parameter_with_state")) => {
            let inner = args.first().ok_or("a parameter without its data")?;
            tensor_ref(pk, *inner)
        }
        // Tensor subclasses: (func, type, func_args, state); only plain tensor/parameter types.
        Some(("torch._tensor", "_rebuild_from_type_v2")) => {
            let [func, ty, fargs, ..] = args else {
                return Err("a malformed _rebuild_from_type_v2 call".into());
            };
            match pk.global(*ty) {
                Some(("torch", "Tensor") | ("torch.nn.parameter", "Parameter")) => {}
                Some((m, n)) => return Err(format!("a tensor subclass {m}.{n}")),
                None => return Err("a tensor of a computed type".into()),
            }
            let inner = pk
                .seq(*fargs)
                .ok_or("a malformed _rebuild_from_type_v2 call")?;
            match pk.global(*func) {
                Some(("torch._utils", "_rebuild_tensor_v2")) => rebuild_v2(pk, inner),
                _ => Err(pk.describe(*func)),
            }
        }
        Some(("torch._utils", n)) => Err(format!(
            "a tensor rebuilt by torch._utils.{n} (sparse, quantized or meta tensors are not \
             converted)"
        )),
        _ => Err(pk.describe(id)),
    }
}

fn usize_of(pk: &Pickle, id: Id, what: &str) -> Result<usize, String> {
    pk.int(id)
        .and_then(|v| usize::try_from(v).ok())
        .ok_or_else(|| format!("its {what} is {}, not a non-negative int", pk.describe(id)))
}

fn usize_seq(pk: &Pickle, id: Id, what: &str) -> Result<Vec<usize>, String> {
    let items = pk
        .seq(id)
        .ok_or_else(|| format!("its {what} is {}, not a tuple", pk.describe(id)))?;
    if items.len() > MAX_DIMS {
        return Err(format!("its {what} has {} dimensions", items.len()));
    }
    items.iter().map(|&i| usize_of(pk, i, what)).collect()
}

/// `_rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, hooks[, metadata])`
/// where storage is `BINPERSID ('storage', torch.XStorage, key, location, numel)`.
fn rebuild_v2(pk: &Pickle, args: &[Id]) -> Result<TensorRef, String> {
    let [storage, offset, size, stride, ..] = args else {
        return Err("a _rebuild_tensor_v2 call with too few arguments".into());
    };
    let Obj::PersId(pid) = pk.get(*storage) else {
        return Err(format!(
            "a tensor whose storage is {}, not a persistent storage id",
            pk.describe(*storage)
        ));
    };
    let desc = pk.seq(*pid).unwrap_or(&[]);
    let [tag, class, key, _location, numel, ..] = desc else {
        return Err("a tensor with a malformed storage id".into());
    };
    if pk.str(*tag) != Some("storage") {
        return Err("a tensor whose persistent id is not a storage".into());
    }
    let storage_class = match pk.global(*class) {
        Some(("torch", n)) => n.to_string(),
        Some((m, n)) => format!("{m}.{n}"),
        None => return Err("a tensor whose storage type is not a torch class".into()),
    };
    let storage_key = match pk.get(*key) {
        Obj::Str(s) => s.clone(),
        Obj::Int(v) => v.to_string(),
        _ => return Err("a tensor whose storage key is not a string".into()),
    };
    let shape = usize_seq(pk, *size, "size")?;
    let strides = usize_seq(pk, *stride, "stride")?;
    if shape.len() != strides.len() {
        return Err(format!(
            "size {shape:?} and stride {strides:?} have different lengths"
        ));
    }
    Ok(TensorRef {
        storage_key,
        storage_class,
        storage_numel: usize_of(pk, *numel, "storage size")?,
        offset: usize_of(pk, *offset, "storage offset")?,
        shape,
        strides,
    })
}

/// Element indices (into the storage) of a strided view, in row-major order; every index is
/// checked to lie inside the storage before this is called.
fn gather_indices(r: &TensorRef, numel: usize) -> Vec<usize> {
    let mut out = Vec::with_capacity(numel);
    if numel == 0 {
        return out;
    }
    let nd = r.shape.len();
    let mut idx = vec![0usize; nd];
    let mut pos = r.offset;
    for _ in 0..numel {
        out.push(pos);
        // odometer increment, innermost dimension first
        for d in (0..nd).rev() {
            idx[d] += 1;
            pos += r.strides[d];
            if idx[d] < r.shape[d] {
                break;
            }
            pos -= r.strides[d] * r.shape[d];
            idx[d] = 0;
        }
    }
    out
}

/// The row-major (contiguous) strides of `shape`.
fn contiguous_strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1usize; shape.len()];
    for d in (0..shape.len().saturating_sub(1)).rev() {
        s[d] = s[d + 1].saturating_mul(shape[d + 1].max(1));
    }
    s
}

fn decode(dtype: SourceDtype, b: &[u8]) -> TensorData {
    match dtype {
        SourceDtype::F32 => TensorData::F32(
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        ),
        SourceDtype::F64 => TensorData::F32(
            b.chunks_exact(8)
                .map(|c| {
                    let mut a = [0u8; 8];
                    a.copy_from_slice(c);
                    f64::from_le_bytes(a) as f32
                })
                .collect(),
        ),
        SourceDtype::F16 => TensorData::F32(
            b.chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
        ),
        SourceDtype::BF16 => TensorData::F32(
            b.chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
        ),
        SourceDtype::I64 => TensorData::I64(
            b.chunks_exact(8)
                .map(|c| {
                    let mut a = [0u8; 8];
                    a.copy_from_slice(c);
                    i64::from_le_bytes(a)
                })
                .collect(),
        ),
    }
}

/// Materialises one tensor: validates its view against the storage record, gathers and converts.
fn materialise(
    path: &Path,
    name: &str,
    r: &TensorRef,
    dtype: SourceDtype,
    storage: &[u8],
) -> Result<TensorData, PthError> {
    let bad = |reason: String| PthError::BadTensor {
        path: path.into(),
        tensor: name.into(),
        reason,
    };
    let item = dtype.size();
    let declared = r
        .storage_numel
        .checked_mul(item)
        .ok_or_else(|| bad(format!("its storage claims {} elements", r.storage_numel)))?;
    if declared != storage.len() {
        return Err(bad(format!(
            "its storage record `data/{}` holds {} bytes, but the storage declares {} elements \
             of {} ({declared} bytes)",
            r.storage_key,
            storage.len(),
            r.storage_numel,
            dtype.name()
        )));
    }
    let numel = r
        .shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| bad(format!("its size {:?} overflows", r.shape)))?;
    if numel > 0 {
        // Last element reached: offset + Σ (size_d − 1)·stride_d, with overflow checks.
        let last = r
            .shape
            .iter()
            .zip(&r.strides)
            .try_fold(r.offset, |a, (&d, &s)| {
                (d - 1).checked_mul(s).and_then(|x| a.checked_add(x))
            })
            .ok_or_else(|| bad("its strides overflow".into()))?;
        if last >= r.storage_numel {
            return Err(bad(format!(
                "size {:?}, stride {:?} and offset {} reach element {last}, past its storage of \
                 {} elements",
                r.shape, r.strides, r.offset, r.storage_numel
            )));
        }
        if numel > r.storage_numel.max(MAX_EXPANDED_NUMEL) {
            return Err(bad(format!(
                "its size {:?} expands a storage of {} elements to {numel} elements",
                r.shape, r.storage_numel
            )));
        }
    }
    let contiguous = numel == 0 || r.strides == contiguous_strides(&r.shape) || numel == 1;
    let bytes: Vec<u8> = if contiguous {
        let start = r.offset * item;
        storage[start..start + numel * item].to_vec()
    } else {
        let mut b = Vec::with_capacity(numel * item);
        for i in gather_indices(r, numel) {
            b.extend_from_slice(&storage[i * item..(i + 1) * item]);
        }
        b
    };
    Ok(decode(dtype, &bytes))
}

/// The state dict as found: its `(key, value)` items, keys the pickle set twice, where it was,
/// and the other top-level keys (all keys for a bare dict).
struct Selected {
    items: Vec<(Id, Id)>,
    repeated: Vec<Id>,
    layout: Layout,
    other_keys: Vec<String>,
}

/// Picks the state dict as mmcv's `load_checkpoint` does: `root['state_dict']` if present, else
/// the root dict itself.
fn select(pk: &Pickle, path: &Path) -> Result<Selected, PthError> {
    let dict = |id: Id| match pk.get(id) {
        Obj::Dict {
            items,
            repeated_keys,
        } => Some((items.clone(), repeated_keys.clone())),
        _ => None,
    };
    let Some((root_items, root_repeats)) = dict(pk.root) else {
        return Err(PthError::NotADict {
            path: path.into(),
            found: pk.describe(pk.root),
        });
    };
    let keys: Vec<String> = root_items
        .iter()
        .map(|(k, _)| pk.str(*k).map_or_else(|| pk.describe(*k), str::to_string))
        .collect();
    if let Some(&(_, sd)) = root_items
        .iter()
        .find(|(k, _)| pk.str(*k) == Some("state_dict"))
    {
        let Some((items, repeats)) = dict(sd) else {
            return Err(PthError::NotADict {
                path: path.into(),
                found: format!("{} under its `state_dict` key", pk.describe(sd)),
            });
        };
        return Ok(Selected {
            items,
            repeated: repeats,
            layout: Layout::StateDictKey,
            other_keys: keys.into_iter().filter(|k| k != "state_dict").collect(),
        });
    }
    Ok(Selected {
        items: root_items,
        repeated: root_repeats,
        layout: Layout::Bare,
        other_keys: keys,
    })
}

/// Reads the state dict of an opened archive (see [`crate::read_pth`]).
pub(crate) fn read(archive: &mut Archive) -> Result<crate::TorchCheckpoint, PthError> {
    let path = archive.path().to_path_buf();
    archive.check_byte_order()?;
    let bytes = archive.pickle()?;
    let pk = crate::pickle::parse(&bytes).map_err(|source| PthError::Pickle {
        path: path.clone(),
        source,
    })?;
    let Selected {
        items,
        repeated: repeats,
        layout,
        other_keys,
    } = select(&pk, &path)?;
    if let Some(&k) = repeats.first() {
        return Err(PthError::DuplicateName {
            path,
            name: pk.str(k).map_or_else(|| pk.describe(k), str::to_string),
            how: "the pickled dict sets it twice",
        });
    }
    // Names (mmcv strips one leading `module.`), tensor descriptions, non-tensors.
    let mut refs = Vec::with_capacity(items.len());
    let mut non_tensors = Vec::new();
    let mut seen = HashSet::new();
    let mut stripped = 0usize;
    for (k, v) in &items {
        let Some(raw) = pk.str(*k) else {
            non_tensors.push((pk.describe(*k), "a key that is not a string".to_string()));
            continue;
        };
        let name = match raw.strip_prefix("module.") {
            Some(rest) => {
                stripped += 1;
                rest.to_string()
            }
            None => raw.to_string(),
        };
        match tensor_ref(&pk, *v) {
            Ok(r) => {
                if !seen.insert(name.clone()) {
                    return Err(PthError::DuplicateName {
                        path,
                        name,
                        how: "once with and once without the `module.` prefix that mmcv strips",
                    });
                }
                refs.push((name, r));
            }
            Err(what) => non_tensors.push((raw.to_string(), what)),
        }
    }
    if !non_tensors.is_empty() {
        return Err(PthError::NonTensor {
            path,
            entries: non_tensors,
            top_level_keys: if layout == Layout::Bare {
                other_keys
            } else {
                Vec::new()
            },
        });
    }
    if refs.is_empty() {
        return Err(PthError::Empty { path });
    }
    // Storages shared by several tensors (views, tied weights) are read once.
    let mut uses: HashMap<&str, usize> = HashMap::new();
    for (_, r) in &refs {
        *uses.entry(r.storage_key.as_str()).or_default() += 1;
    }
    let mut shared: HashMap<String, std::rc::Rc<Vec<u8>>> = HashMap::new();
    let mut tensors = Vec::with_capacity(refs.len());
    for (name, r) in &refs {
        let dtype = storage_dtype(&r.storage_class).map_err(|dt| PthError::UnsupportedStorage {
            path: path.clone(),
            tensor: name.clone(),
            storage: format!("torch.{}", r.storage_class),
            dtype: dt,
        })?;
        let data = if uses[r.storage_key.as_str()] > 1 {
            let bytes = match shared.get(&r.storage_key) {
                Some(b) => b.clone(),
                None => {
                    let b = std::rc::Rc::new(archive.storage(&r.storage_key)?);
                    shared.insert(r.storage_key.clone(), b.clone());
                    b
                }
            };
            materialise(&path, name, r, dtype, &bytes)?
        } else {
            let bytes = archive.storage(&r.storage_key)?;
            materialise(&path, name, r, dtype, &bytes)?
        };
        tensors.push(NamedTensor {
            name: name.clone(),
            shape: r.shape.clone(),
            source_dtype: dtype,
            data,
        });
    }
    tracing::debug!(path = %path.display(), tensors = tensors.len(), "pth state dict read");
    Ok(crate::TorchCheckpoint {
        tensors,
        layout,
        other_keys: if layout == Layout::StateDictKey {
            other_keys
        } else {
            Vec::new()
        },
        stripped_module_prefix: stripped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strided_gather_follows_torch_semantics() {
        // base = arange(24).reshape(4, 6); base.t() has size (6, 4), stride (1, 6)
        let r = TensorRef {
            storage_key: "0".into(),
            storage_class: "FloatStorage".into(),
            storage_numel: 24,
            offset: 0,
            shape: vec![6, 4],
            strides: vec![1, 6],
        };
        let idx = gather_indices(&r, 24);
        assert_eq!(&idx[..5], &[0, 6, 12, 18, 1]);
        // base[::2, 2:]: offset 2, size (2, 4), stride (12, 1)
        let r = TensorRef {
            offset: 2,
            shape: vec![2, 4],
            strides: vec![12, 1],
            ..r
        };
        assert_eq!(gather_indices(&r, 8), [2, 3, 4, 5, 14, 15, 16, 17]);
        assert_eq!(contiguous_strides(&[2, 3, 4]), [12, 4, 1]);
        assert_eq!(contiguous_strides(&[]), Vec::<usize>::new());
    }

    #[test]
    fn views_outside_their_storage_are_refused() {
        let storage = vec![0u8; 16];
        let base = TensorRef {
            storage_key: "0".into(),
            storage_class: "FloatStorage".into(),
            storage_numel: 4,
            offset: 1,
            shape: vec![2, 2],
            strides: vec![2, 1],
        };
        let err = materialise(Path::new("f"), "t", &base, SourceDtype::F32, &storage).unwrap_err();
        assert!(err.to_string().contains("past its storage"), "{err}");
        let huge = TensorRef {
            offset: 0,
            shape: vec![1 << 20, 1 << 10],
            strides: vec![0, 0],
            ..base
        };
        let err = materialise(Path::new("f"), "t", &huge, SourceDtype::F32, &storage).unwrap_err();
        assert!(err.to_string().contains("expands"), "{err}");
        let lying = TensorRef {
            storage_numel: 5,
            shape: vec![1],
            strides: vec![1],
            ..huge
        };
        let err = materialise(Path::new("f"), "t", &lying, SourceDtype::F32, &storage).unwrap_err();
        assert!(err.to_string().contains("holds 16 bytes"), "{err}");
        let overflow = TensorRef {
            storage_numel: 4,
            shape: vec![usize::MAX, 3],
            strides: vec![1, 1],
            ..lying
        };
        let err =
            materialise(Path::new("f"), "t", &overflow, SourceDtype::F32, &storage).unwrap_err();
        assert!(err.to_string().contains("overflow"), "{err}");
    }
}
