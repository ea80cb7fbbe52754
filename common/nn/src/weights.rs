//! Strict safetensors checkpoint loading and the seeded weight generator.
//!
//! The flow mirrors candle's `VarBuilder`:
//!
//! 1. Build a [`WeightSource`] — either from a checkpoint ([`WeightSource::from_file`],
//!    [`WeightSource::checkpoint`]) or a deterministic generator ([`WeightSource::generator`]).
//! 2. Walk the model with [`Vb`] path builders: `vb.pp("layers").pp(3).get(&[out, inp], "weight",
//!    Init::..)`. A request never fails: a missing tensor, a wrong shape, a non-float dtype or
//!    non-finite values are *recorded* and a zero tensor of the requested shape is returned, so one
//!    construction pass collects every problem.
//! 3. Call [`Vb::finish`] (or [`WeightSource::finish`]): it returns a [`LoadReport`] or a single
//!    [`CheckpointError::Validation`] listing every problem, including checkpoint tensors the model
//!    never asked for (unless allowed).
//!
//! Every resolved tensor is recorded (name, shape, values), so [`WeightSource::save_safetensors`]
//! writes exactly what the model consumed — the core of `aligndrive gen-weights`.
//!
//! **Aliases** (a module shared under two names, e.g. HiP-AD's `ego_anchor_encoder` ≡
//! `det_anchor_encoder`): [`Vb::alias`] / [`WeightSource::alias`] declare `alias_prefix ≡
//! canonical_prefix`. A request under either prefix first looks up its own name; if absent in the
//! checkpoint, it looks up the twin name under the other prefix. The generator always derives values
//! from the *canonical* name (so both modules get identical weights) and records only the canonical
//! name (as safetensors' deduplication would). Either name present in a checkpoint counts as used.
//!
//! **Ignored names**: [`Vb::ignore`] marks a name (e.g. BN's `num_batches_tracked`) as consumed if
//! present, without requiring or loading it.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};

use rand::RngExt;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use safetensors::tensor::{Dtype, SafeTensorError, SafeTensors, View};

/// Hint appended to validation failures.
const REGEN_HINT: &str = "fix: export a checkpoint matching this model/config, or regenerate one with \
`aligndrive gen-weights --config <model.toml> --out <file.safetensors>`";

/// An owned, immutable fp32 tensor: row-major `data` of `shape`.
///
/// `data` is an `Arc<[f32]>` so checkpoint tensors, aliased modules and the generator's record share
/// one buffer; clone is cheap.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
    /// Row-major values; `data.len() == shape.iter().product()`.
    pub data: Arc<[f32]>,
}

impl Tensor {
    /// A tensor of zeros with the given shape.
    pub fn zeros(shape: &[usize]) -> Self {
        let n = shape.iter().product();
        Self {
            shape: shape.to_vec(),
            data: vec![0.0; n].into(),
        }
    }

    /// Builds a tensor from values; `None` if `data.len()` does not match the shape.
    pub fn new(shape: &[usize], data: Vec<f32>) -> Option<Self> {
        (shape.iter().product::<usize>() == data.len()).then(|| Self {
            shape: shape.to_vec(),
            data: data.into(),
        })
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.data.len()
    }

    /// The values as a slice.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }
}

/// How the generator initialises a tensor (ignored by the checkpoint backend).
#[derive(Clone, Debug, PartialEq)]
pub enum Init {
    /// N(0, 2/fan_in) — conv weights followed by ReLU.
    KaimingNormal {
        /// Fan-in (in_channels·kh·kw, or in_features).
        fan_in: usize,
    },
    /// U(-bound, bound) — torch's Linear default uses `bound = 1/sqrt(fan_in)` for weight and bias.
    Uniform {
        /// Half-width of the interval.
        bound: f32,
    },
    /// U(low, high) — e.g. BN running variances (must stay positive).
    UniformRange {
        /// Lower end.
        low: f32,
        /// Upper end.
        high: f32,
    },
    /// Every element equals the value.
    Constant(f32),
    /// N(mean, std²) — e.g. LN/BN gains with `mean: 1.0, std: 0.1`.
    Normal {
        /// Mean.
        mean: f32,
        /// Standard deviation.
        std: f32,
    },
    /// Explicit values computed by the caller (e.g. anchors); length must match the shape.
    Values(Vec<f32>),
}

impl Init {
    /// Torch's default Linear init for `fan_in` inputs: `Uniform { bound: 1/sqrt(fan_in) }`.
    pub fn linear(fan_in: usize) -> Self {
        Init::Uniform {
            bound: 1.0 / (fan_in.max(1) as f32).sqrt(),
        }
    }
}

/// One problem found while resolving a model's tensors.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub enum LoadProblem {
    /// The model requested a tensor the checkpoint lacks.
    Missing {
        /// Full dotted name.
        name: String,
        /// Shape the model expects.
        expected: Vec<usize>,
    },
    /// The checkpoint tensor has a different shape.
    ShapeMismatch {
        /// Full dotted name.
        name: String,
        /// Shape the model expects.
        expected: Vec<usize>,
        /// Shape found in the checkpoint.
        actual: Vec<usize>,
    },
    /// The checkpoint tensor is not a float dtype (f16, bf16, f32, f64).
    NotFloat {
        /// Full dotted name.
        name: String,
        /// Dtype found, as safetensors names it.
        dtype: String,
    },
    /// The tensor holds NaN or infinite values.
    NonFinite {
        /// Full dotted name.
        name: String,
        /// Number of non-finite values.
        count: usize,
        /// Total number of values.
        numel: usize,
    },
    /// The checkpoint holds a tensor the model never requested.
    Unexpected {
        /// Full dotted name.
        name: String,
        /// Its shape.
        shape: Vec<usize>,
    },
    /// The same name was requested twice with different shapes (a model-code bug).
    ConflictingRequest {
        /// Full dotted name.
        name: String,
        /// Shape of the first request.
        first: Vec<usize>,
        /// Shape of the later request.
        second: Vec<usize>,
    },
    /// `Init::Values` had the wrong length (a model-code bug).
    BadInit {
        /// Full dotted name.
        name: String,
        /// Explanation.
        reason: String,
    },
}

impl fmt::Display for LoadProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Missing { name, expected } => {
                write!(f, "missing tensor `{name}` (expected shape {expected:?})")
            }
            Self::ShapeMismatch {
                name,
                expected,
                actual,
            } => write!(
                f,
                "tensor `{name}` has shape {actual:?}, the model expects {expected:?} \
                 (checkpoint built for another config?)"
            ),
            Self::NotFloat { name, dtype } => {
                write!(
                    f,
                    "tensor `{name}` has dtype {dtype}, expected f16/bf16/f32/f64"
                )
            }
            Self::NonFinite { name, count, numel } => {
                write!(
                    f,
                    "tensor `{name}` has {count} non-finite values out of {numel}"
                )
            }
            Self::Unexpected { name, shape } => write!(
                f,
                "unexpected tensor `{name}` {shape:?} not used by the model \
                 (pass allow_unexpected to ignore)"
            ),
            Self::ConflictingRequest {
                name,
                first,
                second,
            } => write!(
                f,
                "tensor `{name}` requested with shape {first:?} and again with {second:?} (model bug)"
            ),
            Self::BadInit { name, reason } => {
                write!(f, "bad init for `{name}`: {reason} (model bug)")
            }
        }
    }
}

/// Errors from reading, validating or writing checkpoints.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CheckpointError {
    /// The file could not be opened, mapped or written.
    #[error("cannot access checkpoint `{}`: {source} (check the path and permissions)", path.display())]
    Io {
        /// File concerned.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not a valid safetensors file (truncated, corrupt or absurd header).
    #[error(
        "`{}` is not a valid safetensors file: {source} (truncated or corrupt; re-export it or \
         regenerate with `aligndrive gen-weights --config <model.toml> --out <file>`)",
        path.display()
    )]
    Format {
        /// File concerned (`<memory>` for in-memory buffers).
        path: PathBuf,
        /// Error reported by the safetensors crate.
        #[source]
        source: SafeTensorError,
    },
    /// An in-memory tensor given to [`Checkpoint::from_tensors`] is inconsistent.
    #[error("invalid in-memory tensor `{name}`: {reason}")]
    InvalidTensor {
        /// Tensor name.
        name: String,
        /// What is wrong.
        reason: String,
    },
    /// Writing a safetensors file failed.
    #[error("cannot write safetensors file `{}`: {source}", path.display())]
    Write {
        /// Target file.
        path: PathBuf,
        /// Error reported by the safetensors crate.
        #[source]
        source: SafeTensorError,
    },
    /// The checkpoint does not match the model; every problem is listed.
    #[error("{}", format_problems(source_desc, problems))]
    Validation {
        /// Where the weights came from.
        source_desc: String,
        /// Every problem found, in request order (unexpected tensors last, sorted).
        problems: Vec<LoadProblem>,
    },
}

fn format_problems(source_desc: &str, problems: &[LoadProblem]) -> String {
    let mut s = format!(
        "weights from {source_desc} do not match the model: {} problem(s)\n",
        problems.len()
    );
    for p in problems {
        s.push_str("  - ");
        s.push_str(&p.to_string());
        s.push('\n');
    }
    s.push_str(REGEN_HINT);
    s
}

/// Summary of a successful load.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LoadReport {
    /// Distinct tensors resolved.
    pub tensors: usize,
    /// Total number of scalar parameters resolved.
    pub parameters: usize,
    /// Checkpoint tensors never requested (only non-empty when `allow_unexpected` was set).
    pub unexpected: Vec<String>,
    /// `true` for the generator backend.
    pub generated: bool,
}

#[derive(Debug)]
struct StoredTensor {
    shape: Vec<usize>,
    /// `Err(dtype name)` for non-float tensors.
    data: Result<Arc<[f32]>, String>,
}

/// A checkpoint held as fp32 tensors (f16/bf16/f64 converted at load; other dtypes kept as markers
/// so requests for them report [`LoadProblem::NotFloat`]).
#[derive(Debug, Default)]
pub struct Checkpoint {
    tensors: HashMap<String, StoredTensor>,
    desc: String,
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

enum Backend {
    Checkpoint(Checkpoint),
    Generator { seed: u64 },
}

struct State {
    backend: Backend,
    /// (alias prefix, canonical prefix), both without trailing dot.
    aliases: Vec<(String, String)>,
    /// Resolved tensors by canonical record name.
    records: BTreeMap<String, Tensor>,
    /// Requested names (as requested) with their shapes.
    requested: HashMap<String, Vec<usize>>,
    /// Checkpoint names consumed (found or ignored).
    used: BTreeSet<String>,
    problems: Vec<LoadProblem>,
}

/// The shared weight provider behind every [`Vb`]: a validating checkpoint or a seeded generator.
///
/// Cheap to clone (an `Arc`); all clones and all `Vb`s derived from it share one record of
/// requests and problems.
#[derive(Clone)]
pub struct WeightSource {
    inner: Arc<Mutex<State>>,
}

impl fmt::Debug for WeightSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let st = self.lock();
        match &st.backend {
            Backend::Checkpoint(c) => write!(f, "WeightSource::Checkpoint({})", c.desc),
            Backend::Generator { seed } => write!(f, "WeightSource::Generator {{ seed: {seed} }}"),
        }
    }
}

/// FNV-1a 64 over `bytes`.
fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// SplitMix64 step (used to expand the 64-bit hash into a 32-byte ChaCha seed).
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The RNG for one tensor: ChaCha8 seeded by `FNV-1a64(name) ^ seed`, expanded with SplitMix64.
/// Stable across machines, Rust versions and request order.
fn tensor_rng(seed: u64, name: &str) -> ChaCha8Rng {
    let mut s = fnv1a64(name.as_bytes()) ^ seed;
    let mut key = [0u8; 32];
    for chunk in key.chunks_exact_mut(8) {
        chunk.copy_from_slice(&splitmix64(&mut s).to_le_bytes());
    }
    ChaCha8Rng::from_seed(key)
}

fn generate(seed: u64, name: &str, n: usize, init: &Init) -> Result<Vec<f32>, String> {
    let mut rng = tensor_rng(seed, name);
    Ok(match init {
        Init::KaimingNormal { fan_in } => {
            let std = (2.0 / (*fan_in).max(1) as f32).sqrt();
            (0..n)
                .map(|_| std * rng.sample::<f32, _>(StandardNormal))
                .collect()
        }
        Init::Uniform { bound } => (0..n)
            .map(|_| (2.0 * rng.random::<f32>() - 1.0) * bound)
            .collect(),
        Init::UniformRange { low, high } => (0..n)
            .map(|_| low + (high - low) * rng.random::<f32>())
            .collect(),
        Init::Constant(c) => vec![*c; n],
        Init::Normal { mean, std } => (0..n)
            .map(|_| mean + std * rng.sample::<f32, _>(StandardNormal))
            .collect(),
        Init::Values(v) => {
            if v.len() != n {
                return Err(format!(
                    "Init::Values has {} values, shape needs {n}",
                    v.len()
                ));
            }
            v.clone()
        }
    })
}

/// If `name` lies under `prefix` (equal, or followed by `.`), returns the remainder (with its dot).
fn strip_prefix<'a>(name: &'a str, prefix: &str) -> Option<&'a str> {
    let rest = name.strip_prefix(prefix)?;
    (rest.is_empty() || rest.starts_with('.')).then_some(rest)
}

impl State {
    /// Twin names of `name` under declared aliases, and the canonical name for generation.
    fn twins(&self, name: &str) -> (Vec<String>, String) {
        let mut twins = Vec::new();
        let mut canonical = name.to_string();
        for (alias, canon) in &self.aliases {
            if let Some(rest) = strip_prefix(name, alias) {
                let c = format!("{canon}{rest}");
                canonical = c.clone();
                twins.push(c);
            } else if let Some(rest) = strip_prefix(name, canon) {
                twins.push(format!("{alias}{rest}"));
            }
        }
        (twins, canonical)
    }

    fn get(&mut self, name: &str, shape: &[usize], init: Init) -> Tensor {
        let zeros = || Tensor::zeros(shape);
        if let Some(prev) = self.requested.get(name) {
            if prev.as_slice() != shape {
                self.problems.push(LoadProblem::ConflictingRequest {
                    name: name.into(),
                    first: prev.clone(),
                    second: shape.to_vec(),
                });
                return zeros();
            }
        } else {
            self.requested.insert(name.to_string(), shape.to_vec());
        }
        let (twins, canonical) = self.twins(name);
        let numel: usize = shape.iter().product();
        let (record_name, data) = match &self.backend {
            Backend::Generator { seed } => {
                if let Some(t) = self.records.get(&canonical) {
                    if t.shape.as_slice() == shape {
                        return t.clone();
                    }
                    self.problems.push(LoadProblem::ConflictingRequest {
                        name: name.into(),
                        first: t.shape.clone(),
                        second: shape.to_vec(),
                    });
                    return zeros();
                }
                match generate(*seed, &canonical, numel, &init) {
                    Ok(v) => (canonical, Arc::<[f32]>::from(v)),
                    Err(reason) => {
                        self.problems.push(LoadProblem::BadInit {
                            name: name.into(),
                            reason,
                        });
                        return zeros();
                    }
                }
            }
            Backend::Checkpoint(ck) => {
                let found = std::iter::once(name.to_string())
                    .chain(twins)
                    .find_map(|n| ck.tensors.get(&n).map(|t| (n, t)));
                let Some((found_name, stored)) = found else {
                    self.problems.push(LoadProblem::Missing {
                        name: name.into(),
                        expected: shape.to_vec(),
                    });
                    return zeros();
                };
                self.used.insert(found_name.clone());
                if stored.shape.as_slice() != shape {
                    self.problems.push(LoadProblem::ShapeMismatch {
                        name: found_name,
                        expected: shape.to_vec(),
                        actual: stored.shape.clone(),
                    });
                    return zeros();
                }
                match &stored.data {
                    Ok(d) => (found_name, d.clone()),
                    Err(dtype) => {
                        self.problems.push(LoadProblem::NotFloat {
                            name: found_name,
                            dtype: dtype.clone(),
                        });
                        return zeros();
                    }
                }
            }
        };
        let bad = data.iter().filter(|v| !v.is_finite()).count();
        if bad > 0 {
            self.problems.push(LoadProblem::NonFinite {
                name: record_name,
                count: bad,
                numel,
            });
            return zeros();
        }
        let t = Tensor {
            shape: shape.to_vec(),
            data,
        };
        self.records.insert(record_name, t.clone());
        t
    }
}

impl WeightSource {
    fn with_backend(backend: Backend) -> Self {
        Self {
            inner: Arc::new(Mutex::new(State {
                backend,
                aliases: Vec::new(),
                records: BTreeMap::new(),
                requested: HashMap::new(),
                used: BTreeSet::new(),
                problems: Vec::new(),
            })),
        }
    }

    /// A validating source over a loaded checkpoint.
    pub fn checkpoint(ck: Checkpoint) -> Self {
        Self::with_backend(Backend::Checkpoint(ck))
    }

    /// Loads `path` ([`Checkpoint::load`]) and wraps it.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, CheckpointError> {
        Ok(Self::checkpoint(Checkpoint::load(path)?))
    }

    /// A deterministic generator: each tensor's values come from ChaCha8 seeded by
    /// `FNV-1a64(canonical name) ^ seed`, so request order never matters.
    pub fn generator(seed: u64) -> Self {
        Self::with_backend(Backend::Generator { seed })
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock cannot leave State logically broken (each mutation is a
        // single push/insert), so recover from poisoning.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The root path builder (empty prefix).
    pub fn root(&self) -> Vb {
        Vb {
            source: self.clone(),
            prefix: String::new(),
        }
    }

    /// Declares `alias_prefix ≡ canonical_prefix` (full dotted prefixes). See the module docs.
    pub fn alias(&self, alias_prefix: &str, canonical_prefix: &str) {
        self.lock()
            .aliases
            .push((alias_prefix.to_string(), canonical_prefix.to_string()));
    }

    /// Problems recorded so far (cloned).
    pub fn problems(&self) -> Vec<LoadProblem> {
        self.lock().problems.clone()
    }

    /// Validates the construction pass: `Ok(report)` if no problem was recorded and (unless
    /// `allow_unexpected`) every checkpoint tensor was used; else every problem in one error.
    pub fn finish(&self, allow_unexpected: bool) -> Result<LoadReport, CheckpointError> {
        let st = self.lock();
        let mut problems = st.problems.clone();
        let mut unexpected = Vec::new();
        let (generated, desc) = match &st.backend {
            Backend::Generator { seed } => (true, format!("generator (seed {seed})")),
            Backend::Checkpoint(ck) => {
                let mut names: Vec<&String> = ck
                    .tensors
                    .keys()
                    .filter(|n| !st.used.contains(*n))
                    .collect();
                names.sort_unstable();
                for n in names {
                    if allow_unexpected {
                        unexpected.push(n.clone());
                    } else {
                        problems.push(LoadProblem::Unexpected {
                            name: n.clone(),
                            shape: ck.tensors[n].shape.clone(),
                        });
                    }
                }
                (false, ck.desc.clone())
            }
        };
        if !problems.is_empty() {
            return Err(CheckpointError::Validation {
                source_desc: desc,
                problems,
            });
        }
        Ok(LoadReport {
            tensors: st.records.len(),
            parameters: st.records.values().map(Tensor::numel).sum(),
            unexpected,
            generated,
        })
    }

    /// `(tensors, scalar parameters)` resolved so far whose names `keep` accepts (e.g. one
    /// stage's part of a checkpoint several stages share), cheap to call after building it.
    pub fn resolved_count(&self, keep: impl Fn(&str) -> bool) -> (usize, usize) {
        let st = self.lock();
        st.records
            .iter()
            .filter(|(n, _)| keep(n))
            .fold((0, 0), |(t, p), (_, x)| (t + 1, p + x.numel()))
    }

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

/// A weight-path builder: a [`WeightSource`] plus a dotted prefix. Cheap to clone.
#[derive(Clone, Debug)]
pub struct Vb {
    source: WeightSource,
    prefix: String,
}

impl Vb {
    /// Push a path component: `vb.pp("layers").pp(3)` → prefix `layers.3`.
    pub fn pp(&self, part: impl fmt::Display) -> Vb {
        Vb {
            source: self.source.clone(),
            prefix: self.path(part),
        }
    }

    /// The full dotted name of `name` under this prefix.
    pub fn path(&self, name: impl fmt::Display) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// The current prefix (empty at the root).
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The shared source.
    pub fn source(&self) -> &WeightSource {
        &self.source
    }

    /// Requests tensor `name` of `shape`. Never fails: problems are recorded (see
    /// [`Vb::finish`]) and a zero tensor of `shape` is returned in their place. `init` is used
    /// only by the generator.
    pub fn get(&self, shape: &[usize], name: &str, init: Init) -> Tensor {
        let full = self.path(name);
        self.source.lock().get(&full, shape, init)
    }

    /// Marks `name` under this prefix as consumed if the checkpoint has it (under its own name or
    /// an alias twin), without loading it — for buffers like BN's `num_batches_tracked`.
    pub fn ignore(&self, name: &str) {
        let full = self.path(name);
        let mut st = self.source.lock();
        let (twins, _) = st.twins(&full);
        let present: Vec<String> = match &st.backend {
            Backend::Checkpoint(ck) => std::iter::once(full)
                .chain(twins)
                .filter(|n| ck.tensors.contains_key(n))
                .collect(),
            Backend::Generator { .. } => Vec::new(),
        };
        st.used.extend(present);
    }

    /// Declares `self.path(alias) ≡ self.path(canonical)`: e.g. on the head's vb,
    /// `vb.alias("ego_anchor_encoder", "det_anchor_encoder")`. See the module docs.
    pub fn alias(&self, alias: &str, canonical: &str) {
        self.source.alias(&self.path(alias), &self.path(canonical));
    }

    /// Same as [`WeightSource::finish`].
    pub fn finish(&self, allow_unexpected: bool) -> Result<LoadReport, CheckpointError> {
        self.source.finish(allow_unexpected)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("aligndrive-nn-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(name)
    }

    /// A raw safetensors file from (name, dtype, shape, bytes).
    fn write_raw(path: &Path, tensors: &[(&str, Dtype, Vec<usize>, Vec<u8>)]) {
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

    fn f32_bytes(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    fn problems(err: CheckpointError) -> Vec<LoadProblem> {
        match err {
            CheckpointError::Validation { problems, .. } => problems,
            other => panic!("expected validation error, got {other}"),
        }
    }

    #[test]
    fn resolved_count_filters_by_name() {
        let src = WeightSource::generator(3);
        let vb = src.root();
        let _ = vb
            .pp("a")
            .pp("fc")
            .get(&[3, 2], "weight", Init::Constant(0.5));
        let _ = vb.pp("a").get(&[4], "bias", Init::Constant(0.0));
        let _ = vb.pp("b").get(&[5], "x", Init::Constant(0.0));
        assert_eq!(src.resolved_count(|n| n.starts_with("a.")), (2, 10));
        assert_eq!(src.resolved_count(|n| n.len() > 2), (3, 15));
        assert_eq!(src.resolved_count(|n| n.starts_with("c.")), (0, 0));
    }

    #[test]
    fn collects_every_problem_in_one_pass() {
        let path = tmp("problems.safetensors");
        write_raw(
            &path,
            &[
                ("fc.weight", Dtype::F32, vec![2, 3], f32_bytes(&[0.0; 6])),
                ("fc.bias", Dtype::F32, vec![3], f32_bytes(&[0.0; 3])),
                ("idx", Dtype::I64, vec![2], vec![0u8; 16]),
                ("nan", Dtype::F32, vec![2], f32_bytes(&[1.0, f32::NAN])),
                ("extra", Dtype::F32, vec![1], f32_bytes(&[1.0])),
                ("bn.num_batches_tracked", Dtype::I64, vec![], vec![0u8; 8]),
            ],
        );
        let src = WeightSource::from_file(&path).unwrap();
        let vb = src.root();
        let w = vb.pp("fc").get(&[3, 2], "weight", Init::Constant(0.0));
        assert_eq!(w, Tensor::zeros(&[3, 2]));
        let b = vb.pp("fc").get(&[3], "bias", Init::Constant(0.0));
        assert_eq!(b.shape, [3]);
        vb.get(&[4], "missing", Init::Constant(0.0));
        vb.get(&[2], "idx", Init::Constant(0.0));
        let nan = vb.get(&[2], "nan", Init::Constant(0.0));
        assert_eq!(nan.as_slice(), &[0.0, 0.0]);
        vb.pp("bn").ignore("num_batches_tracked");

        let err = vb.finish(false).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("gen-weights"), "{msg}");
        assert!(msg.contains("fc.weight") && msg.contains("[2, 3]"), "{msg}");
        let ps = problems(err);
        assert_eq!(ps.len(), 5, "{ps:?}");
        assert!(
            matches!(&ps[0], LoadProblem::ShapeMismatch { name, expected, actual }
            if name == "fc.weight" && expected == &[3, 2] && actual == &[2, 3])
        );
        assert!(matches!(&ps[1], LoadProblem::Missing { name, .. } if name == "missing"));
        assert!(
            matches!(&ps[2], LoadProblem::NotFloat { name, dtype } if name == "idx" && dtype == "I64")
        );
        assert!(
            matches!(&ps[3], LoadProblem::NonFinite { name, count: 1, numel: 2 } if name == "nan")
        );
        assert!(matches!(&ps[4], LoadProblem::Unexpected { name, .. } if name == "extra"));
        // allowing unexpected tensors leaves the other four
        assert_eq!(problems(src.finish(true).unwrap_err()).len(), 4);
    }

    #[test]
    fn unexpected_refused_or_allowed_and_f16_converted() {
        let path = tmp("f16.safetensors");
        let h: Vec<u8> = [1.5f32, -2.25]
            .iter()
            .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
            .collect();
        let bf: Vec<u8> = half::bf16::from_f32(3.0).to_le_bytes().to_vec();
        write_raw(
            &path,
            &[
                ("a", Dtype::F16, vec![2], h),
                ("b", Dtype::BF16, vec![1], bf),
                ("c", Dtype::F32, vec![1], f32_bytes(&[0.0])),
            ],
        );
        let src = WeightSource::from_file(&path).unwrap();
        let vb = src.root();
        assert_eq!(
            vb.get(&[2], "a", Init::Constant(0.0)).as_slice(),
            &[1.5, -2.25]
        );
        assert_eq!(vb.get(&[1], "b", Init::Constant(0.0)).as_slice(), &[3.0]);
        let ps = problems(vb.finish(false).unwrap_err());
        assert!(matches!(&ps[..], [LoadProblem::Unexpected { name, .. }] if name == "c"));
        let rep = vb.finish(true).unwrap();
        assert_eq!(rep.unexpected, vec!["c".to_string()]);
        assert_eq!((rep.tensors, rep.parameters, rep.generated), (2, 3, false));
    }

    #[test]
    fn truncated_and_absurd_files_error_cleanly() {
        let good = tmp("good.safetensors");
        write_raw(&good, &[("x", Dtype::F32, vec![64], f32_bytes(&[1.0; 64]))]);
        let bytes = std::fs::read(&good).unwrap();
        for cut in [0, 4, 8, 20, bytes.len() - 1] {
            let p = tmp(&format!("cut{cut}.safetensors"));
            std::fs::write(&p, &bytes[..cut]).unwrap();
            let err = Checkpoint::load(&p).unwrap_err();
            assert!(
                matches!(err, CheckpointError::Format { .. }),
                "cut {cut}: {err}"
            );
            assert!(err.to_string().contains("not a valid safetensors"));
        }
        // header length claiming ~2^63 bytes
        let p = tmp("absurd.safetensors");
        let mut b = (u64::MAX / 2).to_le_bytes().to_vec();
        b.extend_from_slice(b"{}");
        std::fs::write(&p, &b).unwrap();
        assert!(matches!(
            Checkpoint::load(&p),
            Err(CheckpointError::Format { .. })
        ));
        // a header whose tensor claims absurd offsets
        let p = tmp("offsets.safetensors");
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
        let err = Checkpoint::load(tmp("nope.safetensors")).unwrap_err();
        assert!(matches!(err, CheckpointError::Io { .. }) && err.to_string().contains("nope"));
    }

    #[test]
    fn generator_is_deterministic_and_order_free() {
        let build = |seed: u64, reverse: bool| {
            let src = WeightSource::generator(seed);
            let vb = src.root().pp("layers").pp(3);
            let mut names = vec!["a", "b", "c"];
            if reverse {
                names.reverse();
            }
            for n in names {
                vb.get(&[4, 5], n, Init::KaimingNormal { fan_in: 5 });
            }
            src.resolved_tensors()
        };
        let a = build(1, false);
        assert_eq!(a, build(1, true));
        assert_ne!(a, build(2, false));
        assert_eq!(a[0].0, "layers.3.a");
        // values differ between tensors and look like the requested distribution
        assert_ne!(a[0].2, a[1].2);
        let src = WeightSource::generator(0);
        let t = src.root().get(&[10_000], "u", Init::Uniform { bound: 0.5 });
        assert!(t.as_slice().iter().all(|v| v.abs() <= 0.5));
        let m = t.as_slice().iter().sum::<f32>() / 10_000.0;
        assert!(m.abs() < 0.02);
        let bad = src.root().get(&[3], "v", Init::Values(vec![1.0]));
        assert_eq!(bad, Tensor::zeros(&[3]));
        assert!(matches!(
            &problems(src.finish(false).unwrap_err())[..],
            [LoadProblem::BadInit { .. }]
        ));
    }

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
        let path = tmp("gen.safetensors");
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
