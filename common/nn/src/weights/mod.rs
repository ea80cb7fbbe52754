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
//!
//! One submodule per job: [`Tensor`] and [`Init`] (`tensor`), what can go wrong (`problem`),
//! reading safetensors files (`checkpoint`), the seeded generator (`generator`), the validating
//! source with its strict finish (`source`), the path builder (`vb`) and writing what was resolved
//! (`save`).

mod checkpoint;
mod generator;
mod problem;
mod save;
mod source;
mod tensor;
#[cfg(test)]
mod test_files;
mod vb;

pub use checkpoint::Checkpoint;
pub use problem::{CheckpointError, LoadProblem, LoadReport};
pub use source::WeightSource;
pub use tensor::{Init, Tensor};
pub use vb::Vb;
