//! The counting global allocator for the steady-state allocation checks (declare it with
//! `#[global_allocator]` in the test binary): the one the pipeline processes install,
//! `aligndrive_telemetry::heap`, so tests and processes count the same way.

pub use aligndrive_telemetry::heap::{Counting, allocations, live_bytes, thread_allocations};
