//! The shared weight provider behind every [`Vb`]: request resolution and the strict finish.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt;
use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard};

use super::generator::generate;
use super::{Checkpoint, CheckpointError, Init, LoadProblem, LoadReport, Tensor, Vb};

pub(super) enum Backend {
    Checkpoint(Checkpoint),
    Generator { seed: u64 },
}

pub(super) struct State {
    pub(super) backend: Backend,
    /// (alias prefix, canonical prefix), both without trailing dot.
    aliases: Vec<(String, String)>,
    /// Resolved tensors by canonical record name.
    pub(super) records: BTreeMap<String, Tensor>,
    /// Requested names (as requested) with their shapes.
    requested: HashMap<String, Vec<usize>>,
    /// Checkpoint names consumed (found or ignored).
    pub(super) used: BTreeSet<String>,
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

/// If `name` lies under `prefix` (equal, or followed by `.`), returns the remainder (with its dot).
fn strip_prefix<'a>(name: &'a str, prefix: &str) -> Option<&'a str> {
    let rest = name.strip_prefix(prefix)?;
    (rest.is_empty() || rest.starts_with('.')).then_some(rest)
}

impl State {
    /// Twin names of `name` under declared aliases, and the canonical name for generation.
    pub(super) fn twins(&self, name: &str) -> (Vec<String>, String) {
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

    pub(super) fn get(&mut self, name: &str, shape: &[usize], init: Init) -> Tensor {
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

    pub(super) fn lock(&self) -> MutexGuard<'_, State> {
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
}

#[cfg(test)]
mod tests {
    use super::*;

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
    use crate::weights::test_files::{f32_bytes, problems, tmp, write_raw};
    use safetensors::tensor::Dtype;

    #[test]
    fn collects_every_problem_in_one_pass() {
        let (_path_dir, path) = tmp("problems.safetensors");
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
        let (_path_dir, path) = tmp("f16.safetensors");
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
}
