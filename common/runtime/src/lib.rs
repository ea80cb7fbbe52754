//! The runtime of AlignDrive-RT: node lifecycle with an injected clock, deadline and data-age
//! monitors, validity propagation, health, the safe-stop state machine, the control law, the
//! simulated vehicle, the frame sources, the generic stage loop and the launcher's supervisor.
//!
//! Plain logic (clock, stats, monitor, safe_stop, control, vehicle, scene) is unit-tested
//! without processes; the loops (`stage`, `nodes`, `launch`) glue it to `aligndrive-ipc`.
#![deny(missing_docs)]

pub mod clock;
pub mod control;
pub mod drive;
pub mod faults;
pub mod feedback;
pub mod launch;
pub mod monitor;
pub mod nodes;
pub mod notify;
pub mod os;
pub mod pipeline_lock;
pub mod process;
pub mod safe_stop;
pub mod scene;
pub mod stage;
pub mod stats;
pub mod telemetry;
pub mod traffic_light;
pub mod vehicle;

pub use process::{Process, ProcessError};
pub use stage::{Stage, StageError, run_tensor_stage};
