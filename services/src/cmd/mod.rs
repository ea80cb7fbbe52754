//! The launcher's subcommands, one module each: an `Args` (clap) and an `exec`. A new
//! subcommand is a new module here plus one variant and one match arm in `bin/aligndrive.rs`.

pub mod augment;
pub mod bench;
pub mod bench_pipeline;
pub mod bench_tracing;
pub mod check_weights;
pub mod contracts;
pub mod convert;
pub mod faults;
pub mod gen_weights;
pub mod install;
pub mod measured_run;
pub mod record;
pub mod replay;
pub mod run;
pub mod top;
pub mod view;
