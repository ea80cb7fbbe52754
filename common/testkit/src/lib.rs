//! Test support for the model's parity tests and tools (a dev-dependency only):
//! `alloc_count` — a counting global allocator for the steady-state allocation checks;
//! `memory_writes` — bytes a frame changes in the process's writable memory; `payloads` — the
//! stages' four topic payloads as zeroed buffers;
//! `fixtures` — reading the torch reference's safetensors exports;
//! `graph` — the whole graph from one weight source (the one checkpoint generator) with its
//! load report; `perception` — the perception parity comparison of every exported key;
//! `pipeline` — test configurations for multi-process runs; `planning` — the planning stages'
//! inputs for `bench_planning` (torch's file or synthetic); `precision` — the bf16-vs-fp32
//! accuracy of the whole graph and seeded synthetic perception frames; `qos` — topic settings for the
//! runtime's monitor tests; `rig` — a tiny pipeline configuration with a test's own prefixes.
#![deny(missing_docs)]

pub mod alloc_count;
pub mod fixtures;
pub mod graph;
pub mod memory_writes;
pub mod payloads;
pub mod perception;
pub mod pipeline;
pub mod planning;
pub mod precision;
pub mod qos;
pub mod rig;

pub use fixtures::{F64Tensors, FixtureTensor, read_f64, read_safetensors};
pub use graph::{Graph, load_graph};
