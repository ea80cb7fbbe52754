//! Deterministic, seeded fault injection for AlignDrive-RT processes, and the fault matrix.
//!
//! Every process can misbehave on purpose so that deadline monitoring, validation, data-age
//! checks and control's safe stop are proven rather than assumed:
//!
//! * [`FaultPlan`]: one process's plan, parsed from `PROCESS=KIND[@key=value,...]`
//!   ([`GRAMMAR`], [`FAULT_HELP`]) and refused with the grammar quoted when malformed;
//! * [`FaultSources`]: plans from the configuration's `[[faults]]` ([`FaultSpec`]), the
//!   `ALIGNDRIVE_FAULT` environment variable and `--fault` flags, strongest last;
//! * [`FaultInjector`]: the pure per-frame decisions the ipc publisher wrapper asks around
//!   every `send` ([`PublishAction`]), in-place corruption of the loaned sample, the clock
//!   offset and the start-up delay; [`apply`] holds the only side effects;
//! * [`matrix`](mod@matrix) and [`report`]: the `aligndrive faults` matrix (process × kind with
//!   the concrete plan, recoverability and the expected detector), the [`MatrixRunner`]
//!   seam for the closed-loop runner, [`judge`], the JSON record and the table.
//!
//! With the cargo feature `fault-injection` (default) off, [`FaultInjector`] is a zero-sized
//! no-op with the same API whose constructor refuses any plan; parsing, the matrix and the
//! report stay (they are plain data), so the binaries' flags keep working and say why.
#![deny(missing_docs)]

mod apply;
pub mod corrupt;
mod grammar;
mod injector;
pub mod matrix;
mod plan;
pub mod report;
mod sources;

pub use apply::{Applied, apply, apply_startup};
pub use grammar::{FAULT_HELP, GRAMMAR, PlanError};
pub use injector::{FaultInjector, InjectorError, PublishAction};
pub use matrix::{
    Detection, MatrixCell, MatrixRunner, MatrixTiming, matrix, matrix_with, run_matrix,
};
pub use plan::{Corruption, DEFAULT_OUT_OF_RANGE, FaultKind, FaultParams, FaultPlan, Key};
pub use report::{CellResult, ExitObservation, Observations, judge, render_matrix, to_json};
pub use sources::{
    ENV_VAR, FaultSection, FaultSources, FaultSpec, env_value, parse_env, parse_flags, parse_specs,
    plan_to_spec, spec_to_plan,
};
