//! Fixed-size payloads: control command, vehicle state, health and the process table.

use iceoryx2::prelude::ZeroCopySend;

/// Mode of the control loop, carried in every command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(u32)]
pub enum ControlMode {
    /// No valid plan yet (start-up): hold the brake.
    #[default]
    Init = 0,
    /// Following the current valid plan.
    Nominal = 1,
    /// The plan went bad: following the last valid trajectory for a bounded time.
    Hold = 2,
    /// Minimal-risk manoeuvre at the comfortable deceleration.
    ComfortStop = 3,
    /// Minimal-risk manoeuvre at the emergency deceleration.
    EmergencyStop = 4,
    /// Stopped by a minimal-risk manoeuvre; waiting for valid plans.
    Standstill = 5,
}

impl ControlMode {
    /// The mode with this code.
    pub fn from_code(c: u32) -> Option<Self> {
        Some(match c {
            0 => Self::Init,
            1 => Self::Nominal,
            2 => Self::Hold,
            3 => Self::ComfortStop,
            4 => Self::EmergencyStop,
            5 => Self::Standstill,
            _ => return None,
        })
    }

    /// True for every mode but `Nominal`.
    pub fn is_degraded(self) -> bool {
        self != Self::Nominal
    }

    /// Snake-case name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Init => "init",
            Self::Nominal => "nominal",
            Self::Hold => "hold",
            Self::ComfortStop => "comfort_stop",
            Self::EmergencyStop => "emergency_stop",
            Self::Standstill => "standstill",
        }
    }
}

/// What control sends to the vehicle. Every field is finite and within the vehicle limits.
#[derive(
    Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable,
)]
#[repr(C)]
#[type_name("aligndrive::ControlCommand::v2")]
pub struct ControlCommand {
    /// Steering in [-1, 1] (CARLA convention: positive steers right).
    pub steer: f32,
    /// Throttle in [0, 1].
    pub throttle: f32,
    /// Brake in [0, 1].
    pub brake: f32,
    /// Requested longitudinal acceleration (m/s²), the vehicle's authoritative input.
    pub accel: f32,
    /// Speed the controller aims at (m/s).
    pub target_speed: f32,
    /// [`ControlMode`] code.
    pub mode: u32,
    /// Why the mode is degraded: [`crate::Validity`] bits of the plan input.
    pub reason: u32,
    /// Whether the controller stepped for this command ([`ControlCommand::LAW_IDLE`],
    /// [`ControlCommand::LAW_STEPPED`], [`ControlCommand::LAW_REFUSED`]): with `vehicle` it
    /// makes the command reproducible from the plan (process replay).
    pub law_step: u32,
    /// Frame id of the plan this command follows.
    pub plan_frame_id: u64,
    /// The vehicle state control used: world x (m), y (m), yaw (rad), speed (m/s).
    pub vehicle: [f32; 4],
    /// Frame id of the plan the controller stepped on (`law_step` ≠ idle; 0 otherwise).
    pub law_plan_frame_id: u64,
}

impl ControlCommand {
    /// `law_step`: the controller did not step (its output was held, or a safe stop acted).
    pub const LAW_IDLE: u32 = 0;
    /// `law_step`: the controller stepped on the current plan and gave this command's output.
    pub const LAW_STEPPED: u32 = 1;
    /// `law_step`: the controller stepped on the current plan and refused it (control braked).
    pub const LAW_REFUSED: u32 = 2;

    /// The mode, `Init` for an unknown code.
    pub fn mode(&self) -> ControlMode {
        ControlMode::from_code(self.mode).unwrap_or_default()
    }
}

/// What the simulated vehicle publishes.
#[derive(
    Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable,
)]
#[repr(C)]
#[type_name("aligndrive::VehicleState::v1")]
pub struct VehicleState {
    /// World x (m).
    pub x: f32,
    /// World y (m).
    pub y: f32,
    /// Heading (rad, 0 = world +x).
    pub yaw: f32,
    /// Speed (m/s, never negative).
    pub speed: f32,
    /// Acceleration applied in the last step (m/s²).
    pub accel: f32,
    /// Road-wheel steering angle (rad).
    pub steer_angle: f32,
    /// Yaw rate (rad/s).
    pub yaw_rate: f32,
    /// 1 when standing still.
    pub standstill: u32,
    /// Distance driven (m).
    pub odometer: f64,
    /// Frame id of the command applied last.
    pub command_frame_id: u64,
    /// Mode code of the command applied last.
    pub command_mode: u32,
    /// Padding (keeps the layout explicit).
    pub _pad: u32,
}

/// Most inputs a stage reports health for.
pub const MAX_INPUTS: usize = 4;

/// Liveness of one input (openpilot SubMaster style).
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("aligndrive::InputHealth::v2")]
pub struct InputHealth {
    /// Stage index of the input's producer.
    pub producer: u32,
    /// 1: a message arrived within the deadline.
    pub alive: u32,
    /// 1: the last message was valid (and fresh).
    pub valid: u32,
    /// 1: the measured rate lies within 0.8..1.2 of the expected one.
    pub freq_ok: u32,
    /// Measured rate (Hz).
    pub rate_hz: f32,
    /// Age of the last message at receipt (ms).
    pub age_ms: f32,
    /// Messages received.
    pub received: u64,
    /// Deadline misses.
    pub deadline_misses: u64,
    /// Samples rejected by validation (non-finite, wrong declared shape, out of range, stale,
    /// future stamp, duplicate frame id).
    pub rejected: u64,
    /// CLOCK_MONOTONIC time of the last rejection (ns, 0 = never).
    pub last_rejected_ns: u64,
    /// [`crate::Validity`] reason bits of the last rejection.
    pub last_rejected_reason: u32,
    /// Padding.
    pub _pad: u32,
}

/// Lifecycle state of a process, as the process itself reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(u32)]
pub enum ProcState {
    /// Not started, or no report yet.
    #[default]
    Unknown = 0,
    /// Setting up (loading weights, opening services).
    Starting = 1,
    /// Ready to process.
    Ready = 2,
    /// Stopping.
    Stopping = 3,
    /// Exited (launcher view).
    Exited = 4,
    /// Waiting for a restart (launcher view).
    Restarting = 5,
}

impl ProcState {
    /// The state with this code.
    pub fn from_code(c: u32) -> Self {
        match c {
            1 => Self::Starting,
            2 => Self::Ready,
            3 => Self::Stopping,
            4 => Self::Exited,
            5 => Self::Restarting,
            _ => Self::Unknown,
        }
    }

    /// Snake-case name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Unknown => "unknown",
            Self::Starting => "starting",
            Self::Ready => "ready",
            Self::Stopping => "stopping",
            Self::Exited => "exited",
            Self::Restarting => "restarting",
        }
    }
}

/// Latency summary in microseconds.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("aligndrive::LatencySummary::v1")]
pub struct LatencySummary {
    /// Samples.
    pub count: u64,
    /// Median (µs).
    pub p50_us: f32,
    /// 99th percentile (µs).
    pub p99_us: f32,
    /// Maximum (µs).
    pub max_us: f32,
    /// Padding.
    pub _pad: u32,
}

/// Health report of one stage process.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("aligndrive::StageHealth::v3")]
pub struct StageHealth {
    /// Stage index.
    pub stage: u32,
    /// OS process id.
    pub pid: u32,
    /// [`ProcState`] code.
    pub state: u32,
    /// Inputs in use in `inputs`.
    pub n_inputs: u32,
    /// Messages published.
    pub published: u64,
    /// Messages published as invalid.
    pub published_invalid: u64,
    /// Deadline misses over all inputs.
    pub deadline_misses: u64,
    /// CLOCK_MONOTONIC time of the last deadline miss (ns, 0 = never).
    pub last_deadline_miss_ns: u64,
    /// Processing time of the stage (start to end stamp).
    pub process: LatencySummary,
    /// Data age of the primary input at the start of processing.
    pub input_age: LatencySummary,
    /// Sensor time to the end of this stage.
    pub end_to_end: LatencySummary,
    /// Per-input liveness.
    pub inputs: [InputHealth; MAX_INPUTS],
    /// Stage-specific counter (control: commands in a degraded mode; tensor stages: input
    /// frames skipped because a newer one was queued).
    pub extra: u64,
    /// Stage-specific code (control: the [`ControlMode`]; tensor stages: the last frame id
    /// published, low 32 bits).
    pub extra_code: u32,
    /// Control: the [`crate::Validity`] reason bits of its current mode (0 in nominal).
    pub extra_reason: u32,
    /// Heap allocations of the process since it started (all threads), counted by its
    /// allocator (`aligndrive_telemetry::heap`); 0 from a process that does not count. Flat
    /// from one report to the next while frames flow: no allocation per frame.
    pub heap_allocations: u64,
}

/// One row of the launcher's process table.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("aligndrive::ProcessRow::v3")]
pub struct ProcessRow {
    /// Stage index.
    pub stage: u32,
    /// OS process id (0: not running).
    pub pid: u32,
    /// [`ProcState`] code (launcher view merged with the process's own report).
    pub state: u32,
    /// Restarts so far.
    pub restarts: u32,
    /// Exit code of the last exit (-1: none or killed by a signal).
    pub exit_code: i32,
    /// Signal of the last exit (0: none).
    pub exit_signal: i32,
    /// CLOCK_MONOTONIC time of the last deadline miss the process reported (ns, 0 = never).
    pub last_deadline_miss_ns: u64,
    /// CLOCK_MONOTONIC time the launcher found the process not ready within
    /// `runtime.ready_deadline_ms` of its start (ns, 0 = it was on time).
    pub late_start_ns: u64,
    /// Times supervision killed the process because its heartbeat stopped.
    pub supervision_kills: u32,
    /// Padding.
    pub _pad: u32,
}

/// What a process's fault injection reports the moment its fault first takes effect (before a
/// crash, a hang or a delay is carried out), on its `faults/<stage>` topic. Only processes
/// with a plan publish it; the fault matrix uses it as the time origin of a cell.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("aligndrive::FaultNote::v1")]
pub struct FaultNote {
    /// Stage index of the faulted process.
    pub stage: u32,
    /// Floats corrupted in that frame (0: another kind).
    pub corrupted: u32,
    /// The publisher's publish count when it took effect (0 for a slow start).
    pub frame: u64,
    /// CLOCK_MONOTONIC time (ns) it took effect.
    pub time_ns: u64,
}

/// Bytes of `aligndrive_telemetry::StatsTable` (the payload of [`crate::Topic::Stats`]; the
/// telemetry crate checks the two agree).
pub const STATS_TABLE_BYTES: usize = 624;

/// The launcher's process table (openpilot's managerState).
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("aligndrive::ProcessTable::v3")]
pub struct ProcessTable {
    /// Rows in use.
    pub n: u32,
    /// 1 once every process reported ready.
    pub all_ready: u32,
    /// One row per stage, indexed by stage.
    pub rows: [ProcessRow; crate::STAGES],
}
