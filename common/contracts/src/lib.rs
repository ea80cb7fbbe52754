//! The contracts between AlignDrive-RT processes: every topic, its payload and header types,
//! its QoS and its deadlines are defined here and nowhere else.
//!
//! * [`Stage`] names the pipeline stages (and indexes the per-stage stamps of a header).
//! * [`Validity`] is the validity flag with its reason bits; it propagates downstream.
//! * [`FrameHeader`] is the `#[repr(C)]` user header of every topic.
//! * [`TensorLayout`] gives each named tensor's offset, shape and element type ([`Dtype`])
//!   inside a payload of 4-byte words (`[f32]`; `u8` camera pixels pack four to a word); it is
//!   derived from the configuration by producer and consumer alike.
//! * [`Topic`] is the one topic table; [`TopicQos`] derives queue sizes, slice lengths and
//!   deadlines from the configuration, so every process opens every service identically.
//! * [`PipelineId`] is the configuration hash and weights hash every header carries.
//! * [`fields`] lists every field of the header and of the fixed payloads (name, offset, type)
//!   for tools that read them generically.
//! * [`messages`] holds the fixed-size payloads (control command, vehicle state, health).
#![deny(missing_docs)]

pub mod fields;
mod header;
mod identity;
pub mod layout;
pub mod messages;
mod stage;
mod topic;
mod validity;

pub use header::{FrameHeader, MAX_TENSORS, SCHEMA_VERSION, TensorDesc};
pub use identity::{IdentityError, PipelineId, config_hash, weights_hash};
pub use layout::{Dtype, LayoutError, TensorLayout, TensorSpec};
pub use stage::{STAGES, Stage};
pub use topic::{PayloadKind, Topic, TopicQos};
pub use validity::Validity;
