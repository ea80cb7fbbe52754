//! The only code that calls iceoryx2 builders: a node per process, typed publishers and
//! subscribers per [`Topic`], an event loop with arrival deadlines, dead-node detection and
//! the start-up checks (shared-memory space, explicit iceoryx2 configuration, stale resources).
//!
//! The process's output publisher carries its fault injection ([`faults`]): the hooks act at
//! `send`, so every process gets them without code of its own.
//!
//! [`types`] gives the iceoryx2 type details each data topic is opened with (for clients in
//! other languages).
//!
//! [`prefault`] populates every shared-memory segment the process maps before the first frame.
//!
//! Every service is opened with the [`TopicQos`] the contracts derive from the configuration,
//! so all processes agree on queue sizes, slice lengths and deadlines.
//!
//! Nothing here allocates per frame: the ports use this crate's iceoryx2 service variant
//! ([`service::Service`], `ipc::Service` across processes, with the recycling thread-safety
//! policy [`pooled::Pooled`] instead of an `Rc` per loan), and [`EventLoop`] polls the
//! listeners itself instead of iceoryx2's `WaitSet` (`tests/event_loop.rs` counts 0).
#![deny(missing_docs)]

mod error;
pub mod faults;
mod node;
pub mod pooled;
mod ports;
pub mod prefault;
pub mod service;
pub mod startup;
pub mod types;
mod wait;

pub use error::{LoanError, OpenError, PortError, ReceiveError, SendError, WaitError};
pub use node::{Ipc, Liveness};
pub use ports::{
    FixedPublisher, FixedSample, FixedSubscriber, Input, SendReport, TensorPublisher, TensorSample,
    TensorSampleMut, TensorSubscriber,
};
pub use wait::{EventLoop, Wake};

pub use aligndrive_contracts::{Topic, TopicQos};

/// Event ids on every topic's event service.
pub mod event_ids {
    /// A new sample was sent.
    pub const DATA: usize = 1;
    /// A notifier (the producer) appeared.
    pub const CREATED: usize = 10;
    /// A notifier was dropped (clean exit).
    pub const DROPPED: usize = 11;
    /// A notifier's process died (reported by whoever cleaned it up).
    pub const DEAD: usize = 12;
}
