//! `[runtime]`: processes, topics, deadlines and the safe stop (owned by the runtime issue).
//!
//! Every key has a default, so a file with only `[model]` still parses. Times are in
//! milliseconds, rates in hertz, accelerations in m/s².

use std::path::PathBuf;

use serde::Deserialize;

/// Runtime settings.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    /// Prefix of every service name (`<prefix>/perception/features`); tests use a unique one.
    pub service_prefix: String,
    /// iceoryx2 configuration file, loaded explicitly (a relative path resolves against the
    /// directory of this configuration file, never the working directory or the executable's).
    /// Absent: the shipped `config/iceoryx2.toml`, embedded in every binary.
    pub iceoryx2_config: Option<PathBuf>,
    /// Overrides iceoryx2's `[global] prefix` (file-name prefix in /dev/shm and the root path),
    /// so that parallel runs never see each other's resources. Default: iceoryx2's file value.
    pub iceoryx2_prefix: Option<String>,
    /// The pipeline's clock: `lockstep` (simulation time, the default on a machine that
    /// cannot keep up) or `realtime` (the wall clock, as on a vehicle).
    pub clock: ClockMode,
    /// Camera frame rate of the sensor. In lockstep, the simulation time advances one camera
    /// period (`1 / frame_hz`) per frame.
    pub frame_hz: f32,
    /// Rate of the control loop when no plan arrives (a plan arrival also triggers a step).
    pub control_hz: f32,
    /// Integration rate of the simulated vehicle.
    pub vehicle_hz: f32,
    /// Rate of each process's health report.
    pub health_hz: f32,
    /// How long the launcher waits for every process to report ready.
    pub ready_timeout_ms: u64,
    /// A process not ready this long after its start is reported as a late start (process
    /// table, log); the launcher keeps waiting up to `ready_timeout_ms`.
    pub ready_deadline_ms: u64,
    /// Grace period between SIGTERM and SIGKILL when stopping a child.
    pub stop_grace_ms: u64,
    /// Supervision: a ready process whose health heartbeat (published every 1 / `health_hz`
    /// from its loop) has not come for this long is killed and restarted under its restart
    /// policy. Must exceed every stage's worst computation (no heartbeat while computing).
    pub heartbeat_timeout_ms: u64,
    /// Longest time the launcher lets the pipeline drain after the sensor's last frame (it
    /// stops earlier once the last frame was planned).
    pub drain_ms: u64,
    /// Queue sizes shared by every topic.
    pub qos: QosConfig,
    /// Per-stage deadlines and budgets.
    pub stages: StagesConfig,
    /// Restart policy per process.
    pub processes: ProcessesConfig,
    /// Control's hold and minimal-risk manoeuvre.
    pub safe_stop: SafeStopConfig,
    /// The simulated vehicle (kinematic bicycle).
    pub vehicle: VehicleConfig,
    /// The frame source.
    pub sensor: SensorConfig,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self {
            service_prefix: "aligndrive".into(),
            iceoryx2_config: None,
            iceoryx2_prefix: None,
            clock: ClockMode::Lockstep,
            frame_hz: 10.0,
            control_hz: 20.0,
            vehicle_hz: 50.0,
            health_hz: 5.0,
            ready_timeout_ms: 60_000,
            ready_deadline_ms: 2_500,
            stop_grace_ms: 2_000,
            heartbeat_timeout_ms: 1_000,
            drain_ms: 1_000,
            qos: QosConfig::default(),
            stages: StagesConfig::default(),
            processes: ProcessesConfig::default(),
            safe_stop: SafeStopConfig::default(),
            vehicle: VehicleConfig::default(),
            sensor: SensorConfig::default(),
        }
    }
}

/// The clock the sensor and the vehicle share, and what deadlines mean under it.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum ClockMode {
    /// Simulation time: frame `n` is captured at `n / frame_hz`; the sensor renders frame
    /// `n + 1` once the vehicle has integrated control's command of frame `n` over one camera
    /// period, so every frame goes through the whole pipeline whatever the compute takes, and
    /// temporal memory sees `1 / frame_hz` steps. Deadlines of the frame topics are the
    /// stages' compute budgets (`budget_ms`) summed over the loop
    /// ([`RuntimeConfig::loop_budget_ms`]), so a stalled or dead stage is still caught.
    #[default]
    Lockstep,
    /// The wall clock: the camera runs at `frame_hz` whatever the pipeline does, and every
    /// topic's `deadline_ms` and `max_age_ms` are in force (a vehicle).
    Realtime,
}

impl ClockMode {
    /// The configuration value (`lockstep`, `realtime`).
    pub fn name(self) -> &'static str {
        match self {
            ClockMode::Lockstep => "lockstep",
            ClockMode::Realtime => "realtime",
        }
    }
}

/// Queue sizes of every topic (segment size = chunk × (subscribers × (buffer + borrowed) +
/// history + loaned)). How many publishers, subscribers and nodes a service admits is not
/// configurable: the topic table gives the exact numbers.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct QosConfig {
    /// Samples a subscriber queues (safe overflow keeps the newest).
    pub subscriber_buffer: usize,
    /// Samples a subscriber may hold at once.
    pub subscriber_borrowed: usize,
    /// Samples a late subscriber receives on connect.
    pub history: usize,
    /// Samples a publisher may loan at once.
    pub max_loaned: usize,
}

impl Default for QosConfig {
    fn default() -> Self {
        Self {
            subscriber_buffer: 2,
            subscriber_borrowed: 2,
            history: 0,
            max_loaned: 1,
        }
    }
}

/// Deadlines of one stage's output topic. Under `clock = "lockstep"`, the frame topics'
/// `deadline_ms` and `max_age_ms` give way to the budgets (see [`ClockMode::Lockstep`]); the
/// command and vehicle-state topics keep theirs (both are published on wall-clock ticks).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StageBudget {
    /// Processing budget of the stage (wall time from taking its input to its output);
    /// exceeding it marks the output late. In lockstep it also sets the deadlines.
    pub budget_ms: u64,
    /// Arrival deadline: the longest gap between two outputs before consumers call it late.
    pub deadline_ms: u64,
    /// Data age: consumers reject the output when now − sensor time exceeds this.
    pub max_age_ms: u64,
}

impl StageBudget {
    const fn new(budget_ms: u64, deadline_ms: u64, max_age_ms: u64) -> Self {
        Self {
            budget_ms,
            deadline_ms,
            max_age_ms,
        }
    }
}

/// Per-stage budgets, indexed by the stage that produces the topic.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct StagesConfig {
    /// Camera frames.
    pub sensor: StageBudget,
    /// Perception features.
    pub perception: StageBudget,
    /// Drive paths.
    pub drive_path: StageBudget,
    /// Longitudinal plan (the trajectory control follows).
    pub longitudinal: StageBudget,
    /// Control commands.
    pub control: StageBudget,
    /// Vehicle state.
    pub vehicle: StageBudget,
}

impl Default for StagesConfig {
    fn default() -> Self {
        Self {
            sensor: StageBudget::new(20, 250, 100),
            perception: StageBudget::new(80, 300, 200),
            drive_path: StageBudget::new(20, 300, 250),
            longitudinal: StageBudget::new(30, 300, 300),
            control: StageBudget::new(5, 150, 150),
            vehicle: StageBudget::new(5, 100, 100),
        }
    }
}

/// When the launcher restarts a process that exited.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum RestartPolicy {
    /// Report the exit and leave the process dead.
    Never,
    /// Restart after a non-zero exit or a signal, up to `max_restarts` times.
    OnFailure,
}

/// The Linux scheduling policy a process runs under (`sched(7)`).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum SchedPolicy {
    /// `SCHED_OTHER` (the normal time-sharing policy), weighted by `nice`.
    #[default]
    Other,
    /// `SCHED_FIFO` real-time at `priority` (runs until it blocks; control, the vehicle).
    Fifo,
    /// `SCHED_RR` real-time at `priority` (round-robin among equal priorities).
    Rr,
}

impl SchedPolicy {
    /// Whether this is a real-time policy (needs a `priority`, CAP_SYS_NICE or RLIMIT_RTPRIO).
    pub fn is_realtime(self) -> bool {
        matches!(self, Self::Fifo | Self::Rr)
    }

    /// The kernel's name of the policy.
    pub fn kernel_name(self) -> &'static str {
        match self {
            Self::Other => "SCHED_OTHER",
            Self::Fifo => "SCHED_FIFO",
            Self::Rr => "SCHED_RR",
        }
    }
}

/// A set of CPUs (`cpus = [2, 3]` in the file): CPU numbers 0..128 as a bit set, so that the
/// process table stays a plain `Copy` value.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(try_from = "Vec<u32>")]
pub struct CpuSet(u128);

impl CpuSet {
    /// The most CPUs a set can name (numbers `0..MAX_CPUS`).
    pub const MAX_CPUS: u32 = 128;

    /// The set of `cpus`; a number beyond [`CpuSet::MAX_CPUS`] is refused.
    pub fn from_cpus(cpus: &[u32]) -> Result<Self, String> {
        let mut bits = 0u128;
        for &c in cpus {
            if c >= Self::MAX_CPUS {
                return Err(format!(
                    "CPU {c} is beyond the {} CPUs a process entry can name",
                    Self::MAX_CPUS
                ));
            }
            bits |= 1 << c;
        }
        Ok(Self(bits))
    }

    /// Whether the set is empty (the process is not pinned: it runs where its parent may).
    pub fn is_empty(self) -> bool {
        self.0 == 0
    }

    /// The CPU numbers, ascending.
    pub fn cpus(self) -> impl Iterator<Item = u32> {
        (0..Self::MAX_CPUS).filter(move |c| self.0 & (1 << c) != 0)
    }

    /// How many CPUs the set holds.
    pub fn len(self) -> usize {
        self.0.count_ones() as usize
    }
}

impl TryFrom<Vec<u32>> for CpuSet {
    type Error = String;
    fn try_from(v: Vec<u32>) -> Result<Self, String> {
        Self::from_cpus(&v)
    }
}

impl std::fmt::Display for CpuSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let list: Vec<String> = self.cpus().map(|c| c.to_string()).collect();
        write!(f, "[{}]", list.join(","))
    }
}

/// One process of the table: its restart policy and the OS settings it applies to itself at
/// start-up (`aligndrive_runtime::os`, docs/deployment.md).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ProcessPolicy {
    /// Whether to restart.
    pub restart: RestartPolicy,
    /// Most restarts over the run.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    /// Wait before a restart.
    #[serde(default = "default_backoff_ms")]
    pub backoff_ms: u64,
    /// Start the process at all (a replay bench may leave the vehicle out).
    #[serde(default = "default_true")]
    pub enabled: bool,
    /// Scheduling policy: `other` (default), `fifo` or `rr`.
    #[serde(default)]
    pub scheduling: SchedPolicy,
    /// Real-time priority 1..=99 under `fifo` / `rr` (higher runs first); 0 under `other`.
    #[serde(default)]
    pub priority: u8,
    /// Niceness -20..=19 under `other`. Absent: the process's default (perception 10, the
    /// two planners 5, the others 0: the model stages yield the CPU to the safety path and the
    /// camera); [`RuntimeConfig::process_policies`] fills it in.
    #[serde(default)]
    pub nice: Option<i32>,
    /// CPUs the process (and every thread it starts) may run on; empty: not pinned.
    #[serde(default)]
    pub cpus: CpuSet,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)` at start-up: no page of the process is ever
    /// paged out or faulted in late (needs RLIMIT_MEMLOCK = infinity or CAP_IPC_LOCK).
    #[serde(default)]
    pub lock_memory: bool,
    /// Threads of the model stage's pool (rayon, used by faer's products); absent: one per CPU
    /// the process may run on. Model stages only.
    #[serde(default)]
    pub threads: Option<usize>,
    /// Refuse to start when any of these OS settings cannot be applied (else: a warning that
    /// names the limit and the fix, and the process runs without it).
    #[serde(default)]
    pub required: bool,
}

fn default_max_restarts() -> u32 {
    3
}
fn default_backoff_ms() -> u64 {
    500
}
fn default_true() -> bool {
    true
}

/// Niceness of each process when its entry sets none, in pipeline order (sensor .. vehicle).
pub const DEFAULT_NICE: [i32; 6] = [0, 10, 5, 5, 0, 0];

impl ProcessPolicy {
    const fn never() -> Self {
        Self {
            restart: RestartPolicy::Never,
            max_restarts: 0,
            backoff_ms: 500,
            enabled: true,
            scheduling: SchedPolicy::Other,
            priority: 0,
            nice: None,
            cpus: CpuSet(0),
            lock_memory: false,
            threads: None,
            required: false,
        }
    }
    const fn on_failure() -> Self {
        Self {
            restart: RestartPolicy::OnFailure,
            max_restarts: 3,
            ..Self::never()
        }
    }

    /// Checks the OS settings of the entry `runtime.processes.<name>`.
    fn validate(&self, name: &str, model_stage: bool, p: &mut Vec<(String, String)>) {
        let key = |k: &str| format!("runtime.processes.{name}.{k}");
        if self.scheduling.is_realtime() {
            if !(1..=99).contains(&self.priority) {
                p.push((
                    key("priority"),
                    format!(
                        "= {} must be a real-time priority in 1..=99 under scheduling = \"{}\"",
                        self.priority,
                        if self.scheduling == SchedPolicy::Fifo {
                            "fifo"
                        } else {
                            "rr"
                        }
                    ),
                ));
            }
            if self.nice.is_some() {
                p.push((
                    key("nice"),
                    "has no effect under a real-time policy: remove it, or use scheduling = \"other\""
                        .into(),
                ));
            }
        } else if self.priority != 0 {
            p.push((
                key("priority"),
                format!(
                    "= {} applies to scheduling = \"fifo\" or \"rr\" only: set scheduling, or use nice",
                    self.priority
                ),
            ));
        }
        if let Some(n) = self.nice.filter(|n| !(-20..=19).contains(n)) {
            p.push((key("nice"), format!("= {n} must lie in -20..=19")));
        }
        match self.threads {
            Some(_) if !model_stage => p.push((
                key("threads"),
                "applies to the model stages (perception, drive_path, longitudinal) only".into(),
            )),
            Some(0) => p.push((
                key("threads"),
                "must be at least 1 (absent: one per CPU)".into(),
            )),
            _ => {}
        }
    }
}

/// The process table: a policy per process, and how children are started.
/// The safety path (control, vehicle) is never restarted by default: a crash there is a
/// finding, not something to paper over.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ProcessesConfig {
    /// A command every child is started through, like cargo's target runner: the launcher
    /// runs `runner[0] runner[1..] <binary> <args>` (e.g. `["qemu-aarch64", "-L",
    /// "/usr/aarch64-linux-gnu"]` for an aarch64 build on an x86 host). Empty: the binaries
    /// are executed directly.
    pub runner: Vec<String>,
    /// Frame source.
    pub sensor: ProcessPolicy,
    /// Perception graph.
    pub perception: ProcessPolicy,
    /// Drive-path predictor.
    pub drive_path: ProcessPolicy,
    /// Longitudinal planning and selection.
    pub longitudinal: ProcessPolicy,
    /// Control (safe stop, PID).
    pub control: ProcessPolicy,
    /// Simulated vehicle.
    pub vehicle: ProcessPolicy,
}

impl Default for ProcessesConfig {
    fn default() -> Self {
        Self {
            runner: Vec::new(),
            sensor: ProcessPolicy::never(),
            perception: ProcessPolicy::on_failure(),
            drive_path: ProcessPolicy::on_failure(),
            longitudinal: ProcessPolicy::on_failure(),
            control: ProcessPolicy::never(),
            vehicle: ProcessPolicy::never(),
        }
    }
}

/// Control's degraded modes.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SafeStopConfig {
    /// How long the last valid trajectory is followed after the plan went bad.
    pub hold_ms: u64,
    /// Comfortable deceleration of the minimal-risk manoeuvre (negative).
    pub comfort_decel: f32,
    /// Emergency deceleration (negative): used when the plan's producer is dead or no valid
    /// plan exists to steer along.
    pub emergency_decel: f32,
    /// Consecutive valid plans needed to return to nominal from a hold (or from start-up).
    pub recover_valid_plans: u32,
    /// Consecutive valid plans needed to release a minimal-risk manoeuvre (it latches).
    pub release_valid_plans: u32,
    /// Who releases a minimal-risk manoeuvre: `auto` (the simulator) or `manual` (a vehicle:
    /// an operator's release, SIGUSR1 to control, plus the valid plans).
    pub release: ReleasePolicy,
    /// Below this speed the vehicle counts as standing (m/s).
    pub standstill_speed: f32,
}

impl Default for SafeStopConfig {
    fn default() -> Self {
        Self {
            hold_ms: 300,
            comfort_decel: -1.0,
            emergency_decel: -2.5,
            recover_valid_plans: 5,
            release_valid_plans: 10,
            release: ReleasePolicy::Auto,
            standstill_speed: 0.05,
        }
    }
}

/// Who releases control's latched minimal-risk manoeuvre.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum ReleasePolicy {
    /// After `release_valid_plans` consecutive valid plans (the simulator).
    #[default]
    Auto,
    /// After an operator's release and `release_valid_plans` valid plans (a vehicle).
    Manual,
}

/// The kinematic bicycle and the command limits control clamps to.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleConfig {
    /// Wheelbase (m).
    pub wheelbase: f32,
    /// Steering angle at steer = ±1 (rad).
    pub max_steer_angle: f32,
    /// Acceleration at throttle = 1 (m/s²).
    pub max_accel: f32,
    /// Deceleration at brake = 1 (m/s², positive).
    pub max_brake: f32,
    /// Top speed (m/s).
    pub max_speed: f32,
    /// Speed at the start (m/s).
    pub initial_speed: f32,
    /// The vehicle brakes at `max_brake` when no command arrived for this long (ms).
    pub command_timeout_ms: u64,
}

impl Default for VehicleConfig {
    fn default() -> Self {
        Self {
            wheelbase: 2.9,
            max_steer_angle: 0.6,
            max_accel: 3.0,
            max_brake: 8.0,
            max_speed: 30.0,
            initial_speed: 0.0,
            command_timeout_ms: 500,
        }
    }
}

/// Where frames come from.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum FrameSource {
    /// The embedded synthetic scene generator.
    #[default]
    Synthetic,
    /// A recorded sequence file (`replay_file`).
    Replay,
}

/// The stages' key names in `[runtime.stages]` and `[runtime.processes]`, in pipeline order
/// (sensor .. vehicle): the order of [`RuntimeConfig::stage_budgets`] and
/// [`RuntimeConfig::process_policies`].
const STAGE_NAMES: [&str; 6] = [
    "sensor",
    "perception",
    "drive_path",
    "longitudinal",
    "control",
    "vehicle",
];

/// The sensor process.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// Synthetic scene or replay.
    pub source: FrameSource,
    /// Recorded sequence for `source = "replay"`.
    pub replay_file: Option<PathBuf>,
    /// Seed of the synthetic scene.
    pub seed: u64,
    /// The synthetic route's command (official 0..6: LEFT, RIGHT, STRAIGHT, LANEFOLLOW,
    /// CHANGELANELEFT, CHANGELANERIGHT; the route's RoadOption is this + 1).
    pub command: u32,
    /// The synthetic scene's traffic lights (`[runtime.sensor.lights]`).
    pub lights: TrafficLightConfig,
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            source: FrameSource::Synthetic,
            replay_file: None,
            seed: 1,
            command: 3,
            lights: TrafficLightConfig::default(),
        }
    }
}

/// Traffic lights of the synthetic scene: one beside the road every `spacing_m` along the
/// route from `first_m`, all on one cycle green → yellow → red in sim time (frame id /
/// `frame_hz`), rendered into the camera images and reported as ground truth in the frame.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrafficLightConfig {
    /// Whether the scene has traffic lights.
    pub enabled: bool,
    /// Route distance of the first light from the start (m).
    pub first_m: f32,
    /// Route distance between lights (m).
    pub spacing_m: f32,
    /// Green phase (s).
    pub green_s: f32,
    /// Yellow phase (s).
    pub yellow_s: f32,
    /// Red phase (s).
    pub red_s: f32,
    /// Sim time at which the cycle's green phase starts (s; may be negative to start mid-cycle).
    pub offset_s: f32,
}

impl Default for TrafficLightConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            first_m: 40.0,
            spacing_m: 120.0,
            green_s: 8.0,
            yellow_s: 2.0,
            red_s: 8.0,
            offset_s: 0.0,
        }
    }
}

impl RuntimeConfig {
    /// The budget of every stage, in pipeline order (sensor .. vehicle).
    pub fn stage_budgets(&self) -> [StageBudget; 6] {
        let s = &self.stages;
        [
            s.sensor,
            s.perception,
            s.drive_path,
            s.longitudinal,
            s.control,
            s.vehicle,
        ]
    }

    /// Under lockstep, the longest wall time one loop may take when every stage uses its whole
    /// budget: the sum of the six stages' `budget_ms` (sensor render, perception, drive path,
    /// longitudinal, control, the vehicle's integration). Two consecutive outputs of any frame
    /// stage are at most this far apart.
    pub fn loop_budget_ms(&self) -> u64 {
        self.stage_budgets().iter().map(|b| b.budget_ms).sum()
    }

    /// Under lockstep, how long the sensor waits for the vehicle state that answers its last
    /// frame before it reports the fault and renders the next frame on its own clock: twice
    /// the loop budget plus `safe_stop.hold_ms`. A stalled stage is seen by control within one
    /// loop budget, and its hold and minimal-risk manoeuvre keep the simulation time running
    /// from then on, so only a stalled vehicle (the clock itself) gets there.
    pub fn lockstep_wait_ms(&self) -> u64 {
        2 * self.loop_budget_ms() + self.safe_stop.hold_ms
    }

    /// The arrival deadline and maximum data age (ms) consumers apply to the output of stage
    /// `k` (pipeline order) under the configured clock. Realtime: the stage's `deadline_ms`
    /// and `max_age_ms`. Lockstep, for the frame stages (sensor .. longitudinal): the loop
    /// budget as the deadline, and the loop budget plus the budgets from the sensor to stage
    /// `k` as the age (an output is as old as the compute that made it, and is used until
    /// the next one, one loop later); control and the vehicle keep theirs.
    pub fn topic_limits_ms(&self, k: usize) -> (u64, u64) {
        let b = self.stage_budgets();
        match (self.clock, k) {
            (ClockMode::Lockstep, 0..=3) => {
                let upto: u64 = b[..=k].iter().map(|s| s.budget_ms).sum();
                (self.loop_budget_ms(), self.loop_budget_ms() + upto)
            }
            _ => b.get(k).map_or((0, 0), |s| (s.deadline_ms, s.max_age_ms)),
        }
    }

    /// The lockstep rules that involve other sections: temporal memory must see one camera
    /// period as a step it keeps (`memory`: each limit's key and its value in seconds), or
    /// the banks would never merge across frames.
    pub(crate) fn validate_clock(&self, memory: &[(&str, f64)], p: &mut Vec<(String, String)>) {
        if self.clock != ClockMode::Lockstep || self.frame_hz.is_nan() || self.frame_hz <= 0.0 {
            return;
        }
        let period_s = 1.0 / f64::from(self.frame_hz);
        for (key, limit_s) in memory {
            if period_s > *limit_s {
                p.push((
                    "runtime.frame_hz".into(),
                    format!(
                        "= {} Hz gives a camera period of {period_s:.3} s under runtime.clock = \
                         \"lockstep\", longer than {key} = {limit_s} s: temporal memory would be \
                         cleared every frame; raise frame_hz to at least {:.3} (the official \
                         camera runs at 10 Hz)",
                        self.frame_hz,
                        1.0 / limit_s
                    ),
                ));
            }
        }
    }

    /// The policy of every process, in pipeline order (sensor .. vehicle), with an absent
    /// `nice` filled in from [`DEFAULT_NICE`] (real-time entries keep `None`).
    pub fn process_policies(&self) -> [ProcessPolicy; 6] {
        let p = &self.processes;
        let mut all = [
            p.sensor,
            p.perception,
            p.drive_path,
            p.longitudinal,
            p.control,
            p.vehicle,
        ];
        for (policy, nice) in all.iter_mut().zip(DEFAULT_NICE) {
            if !policy.scheduling.is_realtime() {
                policy.nice.get_or_insert(nice);
            }
        }
        all
    }

    /// Publish period (ms) of the process producing each stage's topic, in pipeline order:
    /// the frame stages at `frame_hz`, control at `control_hz`, the vehicle at `vehicle_hz`.
    pub fn producer_periods_ms(&self) -> [f64; 6] {
        let ms = |hz: f32| 1000.0 / f64::from(hz);
        let f = ms(self.frame_hz);
        [f, f, f, f, ms(self.control_hz), ms(self.vehicle_hz)]
    }

    /// The deadline rules, given the time a plan spans (`plan_horizon_ms`, from the planner's
    /// section): a consumer must not accept an output later than its producer can deliver one
    /// (a deadline shorter than the producer's period calls every frame late), and control
    /// must not follow a plan whose end it could reach: the plan's deadline and maximum age
    /// plus the hold after them stay within the plan's horizon.
    fn validate_deadlines(&self, plan_horizon_ms: f64, p: &mut Vec<(String, String)>) {
        let rates = [
            "frame_hz",
            "frame_hz",
            "frame_hz",
            "frame_hz",
            "control_hz",
            "vehicle_hz",
        ];
        let periods = self.producer_periods_ms();
        for k in 0..6 {
            let b = self.stage_budgets()[k];
            if b.deadline_ms > 0 && (b.deadline_ms as f64) < periods[k] {
                p.push((
                    format!("runtime.stages.{}.deadline_ms", STAGE_NAMES[k]),
                    format!(
                        "= {} ms is shorter than the producer's period {:.1} ms (1 / runtime.{}): \
                         every output would be late; raise it to at least {:.0}",
                        b.deadline_ms,
                        periods[k],
                        rates[k],
                        periods[k].ceil()
                    ),
                ));
            }
        }
        let bound = plan_horizon_ms - self.safe_stop.hold_ms as f64;
        let l = &self.stages.longitudinal;
        for (key, v) in [("deadline_ms", l.deadline_ms), ("max_age_ms", l.max_age_ms)] {
            if v as f64 > bound {
                p.push((
                    format!("runtime.stages.longitudinal.{key}"),
                    format!(
                        "= {v} ms is longer than the plan horizon {plan_horizon_ms:.0} ms minus \
                         runtime.safe_stop.hold_ms {} ms = {bound:.0} ms: control could follow a \
                         plan past its end; lower it (or shorten the hold)",
                        self.safe_stop.hold_ms
                    ),
                ));
            }
        }
    }

    /// The OS settings of every process entry, and the runner.
    fn validate_processes(&self, p: &mut Vec<(String, String)>) {
        let pr = &self.processes;
        let entries = [
            ("sensor", pr.sensor, false),
            ("perception", pr.perception, true),
            ("drive_path", pr.drive_path, true),
            ("longitudinal", pr.longitudinal, true),
            ("control", pr.control, false),
            ("vehicle", pr.vehicle, false),
        ];
        for (name, policy, model_stage) in entries {
            policy.validate(name, model_stage, p);
        }
        if pr.runner.first().is_some_and(|r| r.trim().is_empty()) {
            p.push((
                "runtime.processes.runner".into(),
                "the runner's first element (the program) must not be empty".into(),
            ));
        }
    }

    pub(crate) fn validate(&self, plan_horizon_ms: f64, p: &mut Vec<(String, String)>) {
        self.validate_deadlines(plan_horizon_ms, p);
        self.validate_processes(p);
        let mut bad = |k: &str, m: String| p.push((format!("runtime.{k}"), m));
        if self.service_prefix.is_empty()
            || !self
                .service_prefix
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "_-/.".contains(c))
        {
            bad(
                "service_prefix",
                format!(
                    "must be non-empty ASCII letters, digits, `_-/.`, got {:?}",
                    self.service_prefix
                ),
            );
        }
        if let Some(px) = self.iceoryx2_prefix.as_ref().filter(|px| {
            px.is_empty() || !px.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
        }) {
            bad(
                "iceoryx2_prefix",
                format!("must be ASCII letters, digits or `_`, got {px:?}"),
            );
        }
        for (k, v) in [
            ("frame_hz", self.frame_hz),
            ("control_hz", self.control_hz),
            ("vehicle_hz", self.vehicle_hz),
            ("health_hz", self.health_hz),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 1000.0) {
                bad(k, format!("must be a rate in (0, 1000] Hz, got {v}"));
            }
        }
        let q = &self.qos;
        if q.subscriber_buffer == 0 || q.subscriber_borrowed == 0 || q.max_loaned == 0 {
            bad(
                "qos",
                "subscriber_buffer, subscriber_borrowed and max_loaned must be positive".into(),
            );
        }
        for (name, b) in STAGE_NAMES.iter().zip(self.stage_budgets()) {
            if b.deadline_ms == 0 || b.max_age_ms == 0 || b.budget_ms == 0 {
                bad(
                    &format!("stages.{name}"),
                    "budget_ms, deadline_ms and max_age_ms must be positive".into(),
                );
            }
        }
        let health_ms = 1000.0 / f64::from(self.health_hz);
        let slowest = self
            .stage_budgets()
            .iter()
            .map(|b| b.budget_ms)
            .max()
            .unwrap_or(0);
        let floor = slowest as f64 + 2.0 * health_ms;
        if (self.heartbeat_timeout_ms as f64) < floor {
            bad(
                "heartbeat_timeout_ms",
                format!(
                    "= {} ms is below the slowest stage budget ({slowest} ms) plus two health \
                     periods ({:.0} ms) = {floor:.0} ms: healthy stages would be killed",
                    self.heartbeat_timeout_ms,
                    2.0 * health_ms
                ),
            );
        }
        let s = &self.safe_stop;
        for (k, v) in [
            ("comfort_decel", s.comfort_decel),
            ("emergency_decel", s.emergency_decel),
        ] {
            if !(v.is_finite() && v < 0.0 && v >= -self.vehicle.max_brake) {
                bad(
                    &format!("safe_stop.{k}"),
                    format!(
                        "must be negative and no harder than vehicle.max_brake ({}), got {v}",
                        self.vehicle.max_brake
                    ),
                );
            }
        }
        if s.recover_valid_plans == 0 {
            bad("safe_stop.recover_valid_plans", "must be at least 1".into());
        }
        if s.release_valid_plans < s.recover_valid_plans.max(1) {
            bad(
                "safe_stop.release_valid_plans",
                format!(
                    "= {} must be at least safe_stop.recover_valid_plans ({}): leaving a \
                     minimal-risk manoeuvre needs at least the evidence a hold needs",
                    s.release_valid_plans,
                    s.recover_valid_plans.max(1)
                ),
            );
        }
        let v = &self.vehicle;
        for (k, x) in [
            ("wheelbase", v.wheelbase),
            ("max_steer_angle", v.max_steer_angle),
            ("max_accel", v.max_accel),
            ("max_brake", v.max_brake),
            ("max_speed", v.max_speed),
        ] {
            if !(x.is_finite() && x > 0.0) {
                bad(
                    &format!("vehicle.{k}"),
                    format!("must be positive, got {x}"),
                );
            }
        }
        if !(v.initial_speed.is_finite() && (0.0..=v.max_speed).contains(&v.initial_speed)) {
            bad(
                "vehicle.initial_speed",
                format!("must lie in [0, max_speed], got {}", v.initial_speed),
            );
        }
        if self.sensor.command >= 6 {
            bad(
                "sensor.command",
                format!("must be 0..6, got {}", self.sensor.command),
            );
        }
        let l = &self.sensor.lights;
        for (key, v, min) in [
            ("sensor.lights.first_m", l.first_m, 0.0),
            ("sensor.lights.spacing_m", l.spacing_m, 1.0),
            ("sensor.lights.green_s", l.green_s, 0.0),
            ("sensor.lights.yellow_s", l.yellow_s, 0.0),
            ("sensor.lights.red_s", l.red_s, 0.0),
        ] {
            if !(v.is_finite() && v >= min) {
                bad(key, format!("must be a finite number >= {min}, got {v}"));
            }
        }
        if !l.offset_s.is_finite() {
            bad(
                "sensor.lights.offset_s",
                format!("must be finite, got {}", l.offset_s),
            );
        }
        if l.green_s + l.yellow_s + l.red_s <= 0.0 {
            bad(
                "sensor.lights.red_s",
                "the cycle green_s + yellow_s + red_s must be positive".into(),
            );
        }
        if self.sensor.source == FrameSource::Replay && self.sensor.replay_file.is_none() {
            bad(
                "sensor.replay_file",
                "is required when sensor.source = \"replay\"".into(),
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_section_takes_defaults() {
        let r: RuntimeConfig = toml::from_str("").unwrap();
        assert_eq!(r, RuntimeConfig::default());
        let mut p = Vec::new();
        r.validate(3000.0, &mut p);
        assert!(p.is_empty(), "{p:?}");
        assert_eq!(r.safe_stop.comfort_decel, -1.0);
        assert_eq!(r.safe_stop.emergency_decel, -2.5);
        assert_eq!(r.processes.control.restart, RestartPolicy::Never);
        assert_eq!(r.processes.perception.restart, RestartPolicy::OnFailure);
    }

    #[test]
    fn partial_tables_parse() {
        let r: RuntimeConfig = toml::from_str(
            "service_prefix = \"t1\"\n[processes.longitudinal]\nrestart = \"never\"\n\
             [stages.longitudinal]\nbudget_ms = 5\ndeadline_ms = 100\nmax_age_ms = 200\n",
        )
        .unwrap();
        assert_eq!(r.processes.longitudinal.restart, RestartPolicy::Never);
        assert_eq!(r.processes.longitudinal.max_restarts, 3);
        assert_eq!(r.stages.longitudinal.deadline_ms, 100);
    }

    #[test]
    fn bad_values_are_named() {
        let mut r = RuntimeConfig::default();
        r.safe_stop.comfort_decel = 1.0;
        r.frame_hz = 0.0;
        r.service_prefix = "a b".into();
        r.sensor.lights.spacing_m = 0.5;
        r.sensor.lights.offset_s = f32::NAN;
        let mut p = Vec::new();
        r.validate(3000.0, &mut p);
        let keys: Vec<_> = p.iter().map(|(k, _)| k.as_str()).collect();
        assert!(
            keys.contains(&"runtime.sensor.lights.spacing_m"),
            "{keys:?}"
        );
        assert!(keys.contains(&"runtime.sensor.lights.offset_s"), "{keys:?}");
        assert!(
            keys.contains(&"runtime.safe_stop.comfort_decel"),
            "{keys:?}"
        );
        assert!(keys.contains(&"runtime.frame_hz"), "{keys:?}");
        assert!(keys.contains(&"runtime.service_prefix"), "{keys:?}");
    }

    #[test]
    fn deadlines_are_bounded_by_the_plan_horizon_and_the_producer_period() {
        let mut r = RuntimeConfig::default();
        r.stages.longitudinal.deadline_ms = 45_000;
        r.stages.longitudinal.max_age_ms = 2_701;
        r.stages.vehicle.deadline_ms = 10; // vehicle at 50 Hz: 20 ms period
        r.stages.perception.deadline_ms = 99; // frames at 10 Hz: 100 ms period
        let mut p = Vec::new();
        r.validate(3000.0, &mut p);
        let get = |k: &str| {
            p.iter()
                .find(|(key, _)| key == k)
                .map(|(_, m)| m.clone())
                .unwrap_or_else(|| panic!("{k} not refused: {p:?}"))
        };
        let m = get("runtime.stages.longitudinal.deadline_ms");
        assert!(m.contains("45000") && m.contains("2700"), "{m}");
        let m = get("runtime.stages.longitudinal.max_age_ms");
        assert!(m.contains("2701") && m.contains("2700"), "{m}");
        let m = get("runtime.stages.vehicle.deadline_ms");
        assert!(
            m.contains("= 10 ms") && m.contains("20.0 ms") && m.contains("vehicle_hz"),
            "{m}"
        );
        let m = get("runtime.stages.perception.deadline_ms");
        assert!(m.contains("= 99 ms") && m.contains("100.0 ms"), "{m}");
        assert_eq!(p.len(), 4, "{p:?}");
        // At the bounds exactly: accepted.
        r.stages.longitudinal.deadline_ms = 2_700;
        r.stages.longitudinal.max_age_ms = 2_700;
        r.stages.vehicle.deadline_ms = 20;
        r.stages.perception.deadline_ms = 100;
        let mut p = Vec::new();
        r.validate(3000.0, &mut p);
        assert!(p.is_empty(), "{p:?}");
    }

    #[test]
    fn lockstep_deadlines_are_the_budgets_of_the_loop() {
        let mut r = RuntimeConfig::default();
        assert_eq!(r.clock, ClockMode::Lockstep);
        // 20 + 80 + 20 + 30 + 5 + 5 ms.
        assert_eq!(r.loop_budget_ms(), 160);
        assert_eq!(r.lockstep_wait_ms(), 2 * 160 + 300);
        // Frame stages: the loop as deadline; the loop plus the budgets up to the producer as age.
        assert_eq!(r.topic_limits_ms(0), (160, 180));
        assert_eq!(r.topic_limits_ms(3), (160, 160 + 150));
        // Control and the vehicle publish on wall-clock ticks: their own limits.
        assert_eq!(r.topic_limits_ms(4), (150, 150));
        assert_eq!(r.topic_limits_ms(5), (100, 100));
        r.clock = ClockMode::Realtime;
        assert_eq!(r.topic_limits_ms(1), (300, 200));
        assert_eq!(r.topic_limits_ms(3), (300, 300));
    }

    #[test]
    fn os_settings_parse_and_bad_ones_are_named() {
        let r: RuntimeConfig = toml::from_str(
            "[processes]\nrunner = [\"qemu-aarch64\", \"-L\", \"/usr/aarch64-linux-gnu\"]\n\
             [processes.control]\nrestart = \"never\"\nscheduling = \"fifo\"\npriority = 60\n\
             cpus = [1, 3]\nlock_memory = true\nrequired = true\n\
             [processes.perception]\nrestart = \"on_failure\"\nthreads = 4\n",
        )
        .unwrap();
        let c = r.processes.control;
        assert_eq!((c.scheduling, c.priority), (SchedPolicy::Fifo, 60));
        assert_eq!(c.cpus.cpus().collect::<Vec<_>>(), vec![1, 3]);
        assert_eq!(c.cpus.to_string(), "[1,3]");
        assert!(c.lock_memory && c.required);
        assert_eq!(r.processes.runner.len(), 3);
        // `nice` absent: the process's default; real-time entries keep none.
        let p = r.process_policies();
        assert_eq!(p[1].nice, Some(10));
        assert_eq!(p[1].threads, Some(4));
        assert_eq!(p[4].nice, None);
        let mut problems = Vec::new();
        r.validate(3000.0, &mut problems);
        assert!(problems.is_empty(), "{problems:?}");

        let mut bad = RuntimeConfig::default();
        bad.processes.control.scheduling = SchedPolicy::Rr;
        bad.processes.control.nice = Some(-3);
        bad.processes.vehicle.priority = 5;
        bad.processes.sensor.threads = Some(2);
        bad.processes.perception.threads = Some(0);
        bad.processes.drive_path.nice = Some(25);
        let mut p = Vec::new();
        bad.validate(3000.0, &mut p);
        let keys: Vec<_> = p.iter().map(|(k, _)| k.as_str()).collect();
        for k in [
            "runtime.processes.control.priority",
            "runtime.processes.control.nice",
            "runtime.processes.vehicle.priority",
            "runtime.processes.sensor.threads",
            "runtime.processes.perception.threads",
            "runtime.processes.drive_path.nice",
        ] {
            assert!(keys.contains(&k), "{k} not refused: {p:?}");
        }
        assert_eq!(p.len(), 6, "{p:?}");
        let e = toml::from_str::<RuntimeConfig>(
            "[processes.control]\nrestart = \"never\"\ncpus = [128]\n",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("CPU 128"), "{e}");
    }
}
