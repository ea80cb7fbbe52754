//! The one topic table.

use std::time::Duration;

use aligndrive_config::Config;

use crate::layout::{LayoutError, TensorLayout};
use crate::messages::{ControlCommand, ProcessTable, StageHealth, VehicleState};
use crate::{FrameHeader, Stage};

/// Every topic of the pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Topic {
    /// Sensor frame (words: native `u8` BGR images, `f32` rig, ego status, command, target
    /// point).
    Frame,
    /// Perception output (`[f32]`: FPN features, queries, boxes, map).
    Features,
    /// Drive paths (`[f32]`).
    Paths,
    /// Longitudinal plan and the selected trajectory (`[f32]`).
    Plan,
    /// Control command ([`ControlCommand`]).
    Command,
    /// Vehicle state ([`VehicleState`]).
    VehicleState,
    /// Health report of one stage ([`StageHealth`]).
    Health(Stage),
    /// The launcher's process table ([`ProcessTable`]).
    Processes,
    /// Control's sliding-window latency statistics per stage (`aligndrive_telemetry::StatsTable`).
    Stats,
    /// The moment a process's injected fault took effect ([`crate::messages::FaultNote`]).
    Fault(Stage),
}

/// What a topic's payload is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PayloadKind {
    /// A `[f32]` slice described by a [`TensorLayout`].
    Tensors,
    /// A fixed `#[repr(C)]` struct of this many bytes.
    Fixed(usize),
}

impl Topic {
    /// The data topics, in pipeline order.
    pub const DATA: [Topic; 6] = [
        Topic::Frame,
        Topic::Features,
        Topic::Paths,
        Topic::Plan,
        Topic::Command,
        Topic::VehicleState,
    ];

    /// The service name without prefix (`perception/features`).
    pub fn key(self) -> &'static str {
        match self {
            Topic::Frame => "sensor/frame",
            Topic::Features => "perception/features",
            Topic::Paths => "drive_path/paths",
            Topic::Plan => "longitudinal/plan",
            Topic::Command => "control/command",
            Topic::VehicleState => "vehicle/state",
            Topic::Health(s) => match s {
                Stage::Sensor => "health/sensor",
                Stage::Perception => "health/perception",
                Stage::DrivePath => "health/drive_path",
                Stage::Longitudinal => "health/longitudinal",
                Stage::Control => "health/control",
                Stage::Vehicle => "health/vehicle",
            },
            Topic::Processes => "health/processes",
            Topic::Stats => "telemetry/stats",
            Topic::Fault(s) => match s {
                Stage::Sensor => "faults/sensor",
                Stage::Perception => "faults/perception",
                Stage::DrivePath => "faults/drive_path",
                Stage::Longitudinal => "faults/longitudinal",
                Stage::Control => "faults/control",
                Stage::Vehicle => "faults/vehicle",
            },
        }
    }

    /// The full service name: `<prefix>/<key>`.
    pub fn service_name(self, prefix: &str) -> String {
        format!("{prefix}/{}", self.key())
    }

    /// The stage that publishes the topic (`None`: the launcher).
    pub fn producer(self) -> Option<Stage> {
        Some(match self {
            Topic::Frame => Stage::Sensor,
            Topic::Features => Stage::Perception,
            Topic::Paths => Stage::DrivePath,
            Topic::Plan => Stage::Longitudinal,
            Topic::Command => Stage::Control,
            Topic::VehicleState => Stage::Vehicle,
            Topic::Health(s) | Topic::Fault(s) => s,
            Topic::Stats => Stage::Control,
            Topic::Processes => return None,
        })
    }

    /// Publishers of the topic: exactly one process ([`Topic::producer`], or the launcher).
    /// A second sensor or control (a stray process, another pipeline on the same prefix)
    /// cannot create a publisher. A restarted process takes the slot of its dead
    /// predecessor, whose resources node creation cleans first.
    pub const fn publishers(self) -> usize {
        1
    }

    /// Subscriber slots for one observer beside the pipeline's consumers: `aligndrive top`,
    /// `aligndrive faults`' observer or a test (one at a time per pipeline). An observer
    /// never feeds the pipeline; the pipeline's own consumers are [`Topic::consumers`].
    pub const OBSERVERS: usize = 1;

    /// Number of processes of the pipeline that subscribe.
    pub fn consumers(self) -> usize {
        match self {
            Topic::Frame => 1,        // perception
            Topic::Features => 2,     // drive_path, longitudinal
            Topic::Paths => 1,        // longitudinal
            Topic::Plan => 2,         // control, launcher (progress)
            Topic::Command => 2,      // vehicle, launcher (drive summary)
            Topic::VehicleState => 3, // sensor, control, launcher
            Topic::Health(_) => 1,    // launcher
            Topic::Processes => 0,    // tools and tests
            Topic::Stats => 1,        // launcher (and `aligndrive top`)
            Topic::Fault(_) => 0,     // the fault matrix
        }
    }

    /// The payload kind.
    pub fn payload(self) -> PayloadKind {
        match self {
            Topic::Frame | Topic::Features | Topic::Paths | Topic::Plan => PayloadKind::Tensors,
            Topic::Command => PayloadKind::Fixed(size_of::<ControlCommand>()),
            Topic::VehicleState => PayloadKind::Fixed(size_of::<VehicleState>()),
            Topic::Health(_) => PayloadKind::Fixed(size_of::<StageHealth>()),
            Topic::Processes => PayloadKind::Fixed(size_of::<ProcessTable>()),
            Topic::Stats => PayloadKind::Fixed(crate::messages::STATS_TABLE_BYTES),
            Topic::Fault(_) => PayloadKind::Fixed(size_of::<crate::messages::FaultNote>()),
        }
    }

    /// The tensor layout of a tensor topic (`None` for fixed payloads).
    pub fn layout(self, cfg: &Config) -> Option<Result<TensorLayout, LayoutError>> {
        Some(match self {
            Topic::Frame => TensorLayout::frame(cfg),
            Topic::Features => TensorLayout::features(cfg),
            Topic::Paths => TensorLayout::paths(cfg),
            Topic::Plan => TensorLayout::plan(cfg),
            _ => return None,
        })
    }

    /// Every topic, health and process table included.
    pub fn all() -> impl Iterator<Item = Topic> {
        Self::DATA
            .into_iter()
            .chain(Stage::ALL.into_iter().map(Topic::Health))
            .chain(std::iter::once(Topic::Processes))
            .chain(std::iter::once(Topic::Stats))
            .chain(Stage::ALL.into_iter().map(Topic::Fault))
    }
}

/// Port counts, queue sizes, slice length and deadline of one topic, derived from the topic
/// table and the configuration. Every process opens a service with exactly these values
/// (iceoryx2 refuses other deadlines or types and treats the sizes as minimums); the service's
/// creator fixes the port and node counts to the exact numbers the table gives, so once the
/// pipeline runs no other process can add a publisher, and subscribers only up to the one
/// observer slot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TopicQos {
    /// Publishers allowed ([`Topic::publishers`]: 1).
    pub max_publishers: usize,
    /// Subscribers allowed: [`Topic::consumers`] + [`Topic::OBSERVERS`].
    pub max_subscribers: usize,
    /// Nodes that may open the service: every publisher's and subscriber's.
    pub max_nodes: usize,
    /// Subscriber queue length.
    pub buffer: usize,
    /// Samples a subscriber may hold.
    pub borrowed: usize,
    /// History for late subscribers.
    pub history: usize,
    /// Samples a publisher may loan.
    pub max_loaned: usize,
    /// Floats per sample (tensor topics) or 1 (fixed payloads).
    pub slice_len: usize,
    /// Bytes of one chunk (payload plus header).
    pub chunk_bytes: usize,
    /// Arrival deadline of the topic's event service (`None`: no deadline).
    pub deadline: Option<Duration>,
    /// Maximum data age at the consumer (`None`: not checked).
    pub max_age: Option<Duration>,
}

impl TopicQos {
    /// Derives the QoS of `topic` from the configuration.
    pub fn new(topic: Topic, cfg: &Config) -> Result<Self, LayoutError> {
        let r = &cfg.runtime;
        let q = &r.qos;
        let header = size_of::<FrameHeader>();
        let (slice_len, payload_bytes) = match topic.payload() {
            PayloadKind::Tensors => {
                let n = topic
                    .layout(cfg)
                    .map(|l| l.map(|l| l.len()))
                    .transpose()?
                    .unwrap_or(1);
                (n, n * size_of::<f32>())
            }
            PayloadKind::Fixed(b) => (1, b),
        };
        let (deadline, max_age) = match topic {
            Topic::Health(_) | Topic::Processes | Topic::Stats | Topic::Fault(_) => (None, None),
            t => {
                // The producer's deadline and age under the clock (lockstep: from the budgets).
                let (deadline, age) = r.topic_limits_ms(t.producer().map_or(0, Stage::index));
                (
                    Some(Duration::from_millis(deadline)),
                    Some(Duration::from_millis(age)),
                )
            }
        };
        Ok(Self {
            max_publishers: topic.publishers(),
            max_subscribers: topic.consumers() + Topic::OBSERVERS,
            max_nodes: topic.publishers() + topic.consumers() + Topic::OBSERVERS,
            buffer: q.subscriber_buffer,
            borrowed: q.subscriber_borrowed,
            history: q.history,
            max_loaned: q.max_loaned,
            slice_len,
            chunk_bytes: payload_bytes + header,
            deadline,
            max_age,
        })
    }

    /// Chunks of the publisher's data segment: subscribers × (buffer + borrowed) + history +
    /// loaned.
    pub fn chunks(&self) -> usize {
        self.max_subscribers * (self.buffer + self.borrowed) + self.history + self.max_loaned
    }

    /// Bytes of one publisher's data segment.
    pub fn segment_bytes(&self) -> u64 {
        self.chunks() as u64 * self.chunk_bytes as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_prefixed_and_unique() {
        let names: std::collections::HashSet<_> =
            Topic::all().map(|t| t.service_name("t42")).collect();
        assert_eq!(names.len(), Topic::all().count());
        assert!(names.contains("t42/perception/features"));
    }

    #[test]
    fn segment_size_follows_the_formula() {
        let cfg = Config::embedded_default();
        let q = TopicQos::new(Topic::Features, &cfg).unwrap();
        // 2 consumers + 1 observer, buffer 2 + borrowed 2, history 0, 1 loaned.
        assert_eq!(
            (q.max_publishers, q.max_subscribers, q.max_nodes),
            (1, 3, 4)
        );
        assert_eq!(q.chunks(), 3 * 4 + 1);
        assert_eq!(q.segment_bytes(), 13 * q.chunk_bytes as u64);
        // The features deadline under the default's lockstep clock: the loop's budgets.
        let loop_ms = cfg.runtime.loop_budget_ms();
        assert_eq!(q.deadline, Some(Duration::from_millis(loop_ms)));
        let upto = cfg.runtime.stages.sensor.budget_ms + cfg.runtime.stages.perception.budget_ms;
        assert_eq!(q.max_age, Some(Duration::from_millis(loop_ms + upto)));
        // Realtime: the perception stage's own deadline and age, from the config.
        let mut rt = cfg.clone();
        rt.runtime.clock = aligndrive_config::runtime::ClockMode::Realtime;
        let q = TopicQos::new(Topic::Features, &rt).unwrap();
        let p = rt.runtime.stages.perception;
        assert_eq!(q.deadline, Some(Duration::from_millis(p.deadline_ms)));
        assert_eq!(q.max_age, Some(Duration::from_millis(p.max_age_ms)));
        // The vehicle state keeps its own deadline under lockstep (wall-clock ticks).
        let v = TopicQos::new(Topic::VehicleState, &cfg).unwrap();
        let vb = cfg.runtime.stages.vehicle;
        assert_eq!(v.deadline, Some(Duration::from_millis(vb.deadline_ms)));
        let c = TopicQos::new(Topic::Command, &cfg).unwrap();
        assert_eq!(c.slice_len, 1);
    }
}
