//! The loops of the processes that need no model: sensor, control and vehicle.

use std::ops::ControlFlow;
use std::time::Duration;

use aligndrive_config::runtime::{ClockMode, FrameSource};
use aligndrive_contracts::layout::plan as plan_names;
use aligndrive_contracts::messages::{ControlCommand, ControlMode, ProcState, VehicleState};
use aligndrive_contracts::{FrameHeader, Stage, TensorLayout, Topic, Validity};
use aligndrive_ipc::{
    EventLoop, FixedPublisher, FixedSubscriber, Input, Liveness, TensorPublisher, TensorSubscriber,
    Wake,
};
use aligndrive_model::selection::geometry::EgoFrame;
use nalgebra::Point2;

use crate::clock::{Clock, MonotonicClock};
use crate::control::{ControlLaw, PidOutput, PlanView, command_from, decelerate, sanitize};
use crate::feedback::StateInput;
use crate::monitor::{InputMonitor, REJECT_BITS, all_finite};
use crate::process::{Process, ProcessError};
use crate::safe_stop::{Action, SafeStop};
use crate::scene::{Replay, SyntheticScene};
use crate::stats::LatencyStats;
use crate::vehicle::Bicycle;

fn period(hz: f32) -> Duration {
    Duration::from_secs_f64(1.0 / f64::from(hz))
}

/// Runs a loop body and turns its error into a loop break.
fn guarded(
    failure: &mut Option<ProcessError>,
    r: Result<ControlFlow<()>, ProcessError>,
) -> ControlFlow<()> {
    match r {
        Ok(c) => c,
        Err(e) => {
            *failure = Some(e);
            ControlFlow::Break(())
        }
    }
}

/// The sensor: publishes `frames` frames (unlimited when `None`), rendered by the synthetic
/// scene (or copied from a replay) straight into the loaned sample, with the vehicle's pose.
/// Returns after the last frame.
///
/// Under `clock = "realtime"` it runs at `frame_hz` on the wall clock with the vehicle's
/// latest pose. Under `"lockstep"` frame `n + 1` is rendered from the vehicle state at the
/// next frame boundary of the simulation time (the vehicle integrates there once control
/// answered frame `n`; see [`run_vehicle`]), stamped with that time: one camera period after
/// frame `n`. The sensor never waits forever: when that state has not come within
/// [`aligndrive_config::runtime::RuntimeConfig::lockstep_wait_ms`] of the last frame (a stalled
/// vehicle, or a pipeline that never produced a first plan: once control has left `init`, its
/// hold and minimal-risk manoeuvre keep the simulation time running), it logs the fault at
/// WARN, counts it in the health's `extra`, and
/// renders the next frames on its own clock, one camera period apart in both times, from
/// the last pose, marked `LATE` (the pose is not at the frame's time), until the vehicle
/// catches up.
pub fn run_sensor(proc: &mut Process, frames: Option<u64>) -> Result<(), ProcessError> {
    let clock = MonotonicClock;
    let mut publisher = TensorPublisher::new(&proc.ipc, Topic::Frame)?;
    let vehicle: FixedSubscriber<VehicleState> =
        FixedSubscriber::new(&proc.ipc, Topic::VehicleState)?;
    let rt = proc.cfg.runtime.clone();
    let lockstep = rt.clock == ClockMode::Lockstep;
    let sim = SimPeriods::new(&rt);
    let wait_ns = rt.lockstep_wait_ms() * 1_000_000;
    let mut feedback = StateInput::new(
        &rt.vehicle,
        rt.vehicle_hz,
        vehicle.qos(),
        proc.ipc.identity(),
    );
    // Without a vehicle process (a replay bench) the ego is the configured start, unmonitored.
    let monitored = rt.processes.vehicle.enabled;
    let mut scene = SyntheticScene::new(&proc.cfg)?;
    let replay = match (
        proc.cfg.runtime.sensor.source,
        &proc.cfg.runtime.sensor.replay_file,
    ) {
        (FrameSource::Replay, Some(p)) => Some(Replay::open(&proc.cfg.resolve(p), &proc.cfg)?),
        _ => None,
    };
    let mut ego = VehicleState {
        speed: proc.cfg.runtime.vehicle.initial_speed,
        ..VehicleState::default()
    };
    let mut frame_id = 0u64;
    // Lockstep: the simulation time of the next frame, the state captured at it, when the
    // last frame went out (wall), and the stalled-vehicle episodes.
    let mut next_sim_ns = 0u64;
    let mut at_boundary: Option<(u64, VehicleState)> = None;
    let mut last_frame_ns = clock.now_ns();
    let (mut waiting_too_long, mut stalls) = (false, 0u64);
    let mut stats = LatencyStats::default();
    let mut failure = None;
    proc.set_state(ProcState::Ready)?;
    tracing::info!(frames = ?frames, clock = rt.clock.name(), "sensor ready");
    let stop = std::sync::Arc::clone(&proc.stop);
    // Lockstep polls the vehicle state at the vehicle's rate; realtime ticks at the camera's.
    let tick = if lockstep {
        period(rt.vehicle_hz)
    } else {
        period(rt.frame_hz)
    };
    EventLoop::run(&[], Some(tick), &stop, |_wake| {
        let r = (|| {
            if frames.is_some_and(|n| frame_id >= n) {
                return Ok(ControlFlow::Break(()));
            }
            // A rejected vehicle state is never stamped into a frame (the pose would poison
            // every stage's ego frame): the last accepted one stays, and a frame whose ego is
            // not fresh and valid is marked invalid with the input's reasons (the plan made
            // from it is then invalid: control holds, then stops).
            let now = clock.now_ns();
            while let Some(sample) = vehicle.receive()? {
                let (h, s) = (*sample.user_header(), *sample.payload());
                if feedback.on_sample(now, &h, &s).is_ok() {
                    ego = s;
                    if lockstep && at_boundary.is_none() && h.sim_time_ns >= next_sim_ns {
                        at_boundary = Some((h.sim_time_ns, s));
                    }
                }
            }
            let mut ego_validity = if monitored {
                feedback.status(now).inherited().0
            } else {
                0
            };
            let mut frame_ego = ego;
            let mut sim_time_ns = now;
            if lockstep && monitored {
                match at_boundary.take() {
                    Some((t, s)) => {
                        if waiting_too_long {
                            tracing::warn!(
                                sim_s = t as f64 * 1e-9,
                                "lockstep: the vehicle's clock caught up"
                            );
                        }
                        waiting_too_long = false;
                        (frame_ego, sim_time_ns) = (s, t);
                    }
                    None => {
                        let since = now.saturating_sub(last_frame_ns);
                        // Waiting on its own clock: a frame per camera period.
                        let due = if waiting_too_long {
                            sim.frame_ns
                        } else {
                            wait_ns
                        };
                        if since < due {
                            // Still alive while waiting (the launcher's supervision).
                            proc.health.inputs[0] = feedback.monitor().health(now);
                            proc.health.n_inputs = 1;
                            proc.maybe_publish_health(now)?;
                            return Ok(ControlFlow::Continue(()));
                        }
                        if !waiting_too_long {
                            stalls += 1;
                            tracing::warn!(
                                frame = frame_id,
                                wait_ms = rt.lockstep_wait_ms(),
                                sim_s = next_sim_ns as f64 * 1e-9,
                                "lockstep: frame not answered within the wait bound (no vehicle \
                                 state at the next frame's simulation time: the vehicle is stalled, \
                                 or control has not left init); frames go on at the camera rate \
                                 from the last pose, marked late"
                            );
                        }
                        waiting_too_long = true;
                        sim_time_ns = next_sim_ns;
                        ego_validity |= Validity::LATE;
                    }
                }
                next_sim_ns = sim.next_boundary(sim_time_ns);
            } else if lockstep {
                // No vehicle (a replay bench): the camera's own simulation clock.
                sim_time_ns = frame_id * sim.frame_ns;
            }
            let start = clock.now_ns();
            let mut sample = publisher.loan()?;
            match &replay {
                Some(r) => r.frame_into(frame_id as usize, sample.payload_mut()),
                None => scene.render(frame_id, &frame_ego, sample.payload_mut())?,
            }
            let end = clock.now_ns();
            let h = sample.user_header_mut();
            let declared = *h;
            *h = FrameHeader::new(Stage::Sensor, frame_id, start);
            h.n_tensors = declared.n_tensors;
            h.layout_id = declared.layout_id;
            h.tensors = declared.tensors;
            h.ego = [frame_ego.x, frame_ego.y, frame_ego.yaw, frame_ego.speed];
            h.validity = ego_validity;
            h.sim_time_ns = if lockstep { sim_time_ns } else { start };
            h.stage_start_ns[0] = start;
            h.stage_end_ns[0] = end;
            h.publish_time_ns = clock.now_ns();
            let sent = *h;
            publisher.send(sample)?;
            proc.sent(&sent);
            last_frame_ns = end;
            stats.record_ns(end - start);
            frame_id += 1;
            proc.health.published = frame_id;
            if ego_validity != 0 {
                proc.health.published_invalid += 1;
            }
            proc.health.extra = stalls;
            proc.health.inputs[0] = feedback.monitor().health(now);
            proc.health.n_inputs = u32::from(monitored);
            proc.health.process = stats.summary();
            proc.maybe_publish_health(end)?;
            Ok(ControlFlow::Continue(()))
        })();
        guarded(&mut failure, r)
    })?;
    if let Some(e) = failure {
        return Err(e);
    }
    tracing::info!(frames = frame_id, "sensor done");
    proc.set_state(ProcState::Stopping)?;
    Ok(())
}

/// The simulated vehicle: integrates the kinematic bicycle under the latest command and
/// publishes its state on every tick (`vehicle_hz`, wall clock).
///
/// Under `clock = "realtime"` it integrates the wall time between ticks. Under `"lockstep"`
/// it is the clock the sensor follows: it integrates simulation time only as far as it is
/// granted ([`lockstep_grant`]): one camera period (to the next frame boundary) for
/// control's first command on a new frame's plan, one control period for a command in a
/// minimal-risk manoeuvre or in a hold on a late or dead plan (the world does not wait for a
/// stalled pipeline), nothing otherwise (a start-up or nominal command between frames). A
/// grant is integrated at once in steps of at most `1 / vehicle_hz` that stop at every frame
/// boundary, where a state is published for the sensor's next frame.
///
/// Control's silence is a fault here too: when no valid command (finite, in range, fresh by
/// its publish time) came within `[runtime.vehicle] command_timeout_ms`, the vehicle brakes
/// at `max_brake` on its own, at the latest one vehicle period (`1 / vehicle_hz`) after the
/// timeout ran out: bound = `command_timeout_ms + 1000 / vehicle_hz` ms after the last valid
/// command (in lockstep the simulation time then runs with the wall clock while it brakes).
/// The episode is logged once at WARN and counted in the health's `extra`.
pub fn run_vehicle(proc: &mut Process) -> Result<(), ProcessError> {
    let clock = MonotonicClock;
    let commands: FixedSubscriber<ControlCommand> =
        FixedSubscriber::new(&proc.ipc, Topic::Command)?;
    let publisher: FixedPublisher<VehicleState> =
        FixedPublisher::new(&proc.ipc, Topic::VehicleState)?;
    let rt = proc.cfg.runtime.clone();
    let vcfg = rt.vehicle.clone();
    let lockstep = rt.clock == ClockMode::Lockstep;
    let sim = SimPeriods::new(&rt);
    let mut car = Bicycle::new(&vcfg);
    let timeout_ns = vcfg.command_timeout_ms * 1_000_000;
    let mut last: Option<(u64, FrameHeader, ControlCommand)> = None;
    let mut fallback = 0u64;
    let mut braking = true;
    let mut episodes = 0u64;
    let mut last_step = clock.now_ns();
    // Lockstep: the simulation time reached, the time granted, the last frame answered.
    let (mut sim_ns, mut granted_ns) = (0u64, 0u64);
    let mut answered: Option<u64> = None;
    let mut monitor = InputMonitor::new(
        Stage::Control,
        rt.control_hz,
        commands.qos(),
        proc.ipc.identity(),
    );
    let mut failure = None;
    proc.set_state(ProcState::Ready)?;
    let stop = std::sync::Arc::clone(&proc.stop);
    let inputs: [&dyn Input; 1] = [&commands];
    EventLoop::run(&inputs, Some(period(rt.vehicle_hz)), &stop, |wake| {
        let r = (|| {
            let now = clock.now_ns();
            let publish = |proc: &mut Process,
                           car: &Bicycle,
                           last: &Option<(u64, FrameHeader, ControlCommand)>,
                           sim_ns: u64|
             -> Result<(), ProcessError> {
                let now = clock.now_ns();
                let mut h = FrameHeader::new(Stage::Vehicle, 0, now);
                if let Some((_, ch, _)) = last {
                    h.inherit(ch);
                    h.sensor_time_ns = now;
                    h.validity = 0;
                }
                h.sim_time_ns = if lockstep { sim_ns } else { now };
                let s = *car.state();
                h.ego = [s.x, s.y, s.yaw, s.speed];
                h.stage_start_ns[Stage::Vehicle.index()] = now;
                h.stage_end_ns[Stage::Vehicle.index()] = clock.now_ns();
                h.publish_time_ns = clock.now_ns();
                publisher.publish(&h, s)?;
                // The trace logs a step only once it follows a command about a camera frame
                // (not the start-up steps nor control's init commands, which carry frame id 0
                // and would precede frame 0 in time).
                if h.stage_end_ns[Stage::Sensor.index()] != 0 {
                    proc.sent(&h);
                }
                proc.health.published += 1;
                Ok(())
            };
            let valid_cmd = |last: &Option<(u64, FrameHeader, ControlCommand)>, now: u64| {
                last.as_ref()
                    .filter(|(t, _, _)| now - t <= timeout_ns)
                    .map(|(_, _, c)| *c)
            };
            match wake {
                Wake::Data(_) => {
                    while let Some(sample) = commands.receive()? {
                        let (h, c) = (*sample.user_header(), *sample.payload());
                        // An exact re-send (duplicate, frozen control) is counted, ignored.
                        if monitor.is_resend(now, &h) {
                            continue;
                        }
                        // A command is as old as control's decision (its publish time):
                        // the sensor time it carries is the plan's, whose age control
                        // judges itself and keeps deciding on in a hold or a safe stop.
                        let mut own = h;
                        own.sensor_time_ns = h.publish_time_ns;
                        let v = monitor.on_arrival(now, &own);
                        // A stale command (a frozen control resending an old one) or one
                        // out of range or not finite is never applied: the command
                        // watchdog brakes when no good one comes.
                        if v.0 & REJECT_BITS & !h.validity != 0 {
                            // Counted as rejected by the monitor.
                        } else if command_ok(&c, &vcfg) {
                            last = Some((now, h, c));
                            if lockstep {
                                let g = lockstep_grant(&h, &c, answered);
                                if g.new_frame {
                                    answered = Some(c.plan_frame_id);
                                }
                                granted_ns = match g.until {
                                    Grant::NextFrame => sim.next_boundary(granted_ns.max(sim_ns)),
                                    Grant::ControlPeriod => granted_ns.max(sim_ns) + sim.control_ns,
                                    Grant::None => granted_ns,
                                };
                            }
                        } else {
                            monitor.flag_last(Validity::NON_FINITE | Validity::OUT_OF_RANGE);
                        }
                    }
                    if lockstep && sim_ns < granted_ns {
                        // Integrate the grant at once, stopping (and publishing) at every
                        // frame boundary: the sensor renders from the boundary's state.
                        let cmd = valid_cmd(&last, now);
                        while sim_ns < granted_ns {
                            let dt = sim
                                .step_ns
                                .min(granted_ns - sim_ns)
                                .min(sim.next_boundary(sim_ns) - sim_ns);
                            car.step(cmd.as_ref(), dt as f32 * 1e-9);
                            sim_ns += dt;
                            if sim_ns.is_multiple_of(sim.frame_ns) || sim_ns == granted_ns {
                                publish(proc, &car, &last, sim_ns)?;
                            }
                        }
                        last_step = now;
                    }
                }
                Wake::Missed(_) => {
                    monitor.on_deadline_miss(now);
                    proc.health.deadline_misses += 1;
                    proc.health.last_deadline_miss_ns = now;
                }
                Wake::Tick => {
                    let dt_ns = now - last_step;
                    last_step = now;
                    let cmd = valid_cmd(&last, now);
                    if cmd.is_none() {
                        // The vehicle's own fallback: no valid command within the timeout.
                        fallback += 1;
                        if !braking && last.is_some() {
                            episodes += 1;
                            tracing::warn!(
                                episodes,
                                timeout_ms = vcfg.command_timeout_ms,
                                speed = car.state().speed,
                                "no valid command from control within the timeout: braking at max_brake"
                            );
                        }
                    } else if braking && episodes > 0 {
                        tracing::warn!("valid commands from control again");
                    }
                    braking = cmd.is_none();
                    proc.health.extra = fallback;
                    proc.health.extra_code = u32::from(cmd.is_none());
                    if !lockstep {
                        car.step(cmd.as_ref(), (dt_ns as f32 * 1e-9).min(0.1));
                    } else if cmd.is_none() && last.is_some() {
                        // Control is gone: the world does not wait, the fallback brakes in
                        // simulation time running with the wall clock (up to each boundary).
                        let dt = dt_ns
                            .min(100_000_000)
                            .min(sim.next_boundary(sim_ns) - sim_ns);
                        car.step(None, dt as f32 * 1e-9);
                        sim_ns += dt;
                        granted_ns = granted_ns.max(sim_ns);
                    }
                    publish(proc, &car, &last, sim_ns)?;
                }
                _ => {}
            }
            proc.health.inputs[0] = monitor.health(now);
            proc.health.n_inputs = 1;
            proc.maybe_publish_health(now)?;
            Ok(ControlFlow::Continue(()))
        })();
        guarded(&mut failure, r)
    })?;
    if let Some(e) = failure {
        return Err(e);
    }
    proc.set_state(ProcState::Stopping)?;
    Ok(())
}

/// The lockstep clock's periods (ns): a camera frame, a control period, a vehicle step.
#[derive(Debug, Clone, Copy)]
pub struct SimPeriods {
    /// One camera period (`1 / frame_hz`).
    pub frame_ns: u64,
    /// One control period (`1 / control_hz`).
    pub control_ns: u64,
    /// One vehicle integration step (`1 / vehicle_hz`).
    pub step_ns: u64,
}

impl SimPeriods {
    /// The periods of the configuration's rates.
    pub fn new(rt: &aligndrive_config::runtime::RuntimeConfig) -> Self {
        let ns = |hz: f32| ((1e9 / f64::from(hz)).round() as u64).max(1);
        Self {
            frame_ns: ns(rt.frame_hz),
            control_ns: ns(rt.control_hz),
            step_ns: ns(rt.vehicle_hz),
        }
    }

    /// The first frame boundary (a multiple of the camera period) after `t`.
    pub fn next_boundary(&self, t: u64) -> u64 {
        (t / self.frame_ns + 1) * self.frame_ns
    }
}

/// How far one command lets the lockstep vehicle integrate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Grant {
    /// Nothing: the vehicle waits (start-up, or a nominal command between frames).
    None,
    /// To the next frame boundary: control answered a new frame.
    NextFrame,
    /// One control period: control acts on its own (a minimal-risk manoeuvre, or a hold on a
    /// late or dead plan), and the world goes on meanwhile.
    ControlPeriod,
}

/// A command's grant, and whether it answers a new frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CommandGrant {
    /// How far the vehicle may integrate.
    pub until: Grant,
    /// The command is control's first on a plan of a frame later than `answered`.
    pub new_frame: bool,
}

/// The lockstep rule for one valid command (header `h`, command `c`) given the last frame
/// already answered: control's first command on a new frame's plan grants the rest of the
/// camera period; a command in a minimal-risk manoeuvre, or in a hold whose reason is a late,
/// missing, stale or dead plan, grants one control period; anything else nothing.
pub fn lockstep_grant(h: &FrameHeader, c: &ControlCommand, answered: Option<u64>) -> CommandGrant {
    // A plan contributed: the longitudinal stage's publish time travels in the header.
    let from_plan = h.stage_publish_ns[Stage::Longitudinal.index()] != 0;
    let new_frame = from_plan && answered.is_none_or(|a| c.plan_frame_id > a);
    let mode = ControlMode::from_code(c.mode).unwrap_or_default();
    let waiting =
        Validity::LATE | Validity::MISSING_INPUT | Validity::STALE | Validity::PRODUCER_DEAD;
    let acting = matches!(
        mode,
        ControlMode::ComfortStop | ControlMode::EmergencyStop | ControlMode::Standstill
    ) || (mode == ControlMode::Hold && c.reason & waiting != 0);
    let until = if new_frame {
        Grant::NextFrame
    } else if acting {
        Grant::ControlPeriod
    } else {
        Grant::None
    };
    CommandGrant { until, new_frame }
}

/// Whether a command may be applied: finite and within the vehicle's range.
fn command_ok(c: &ControlCommand, v: &aligndrive_config::runtime::VehicleConfig) -> bool {
    let f = [c.steer, c.throttle, c.brake, c.accel, c.target_speed];
    f.iter().all(|x| x.is_finite())
        && c.steer.abs() <= 1.0
        && (0.0..=1.0).contains(&c.throttle)
        && (0.0..=1.0).contains(&c.brake)
        && (-v.max_brake..=v.max_accel).contains(&c.accel)
}

/// Largest distance (m) a plan's points may lie from the ego, and largest displacement.
const MAX_PLAN_M: f32 = 1.0e3;

/// Range and index checks of a plan that is finite and well shaped: the selected and the
/// fastest waypoints within [`MAX_PLAN_M`], the command, light state, mode and candidate
/// non-negative integers (command 0..6, light 0..4), the scene's light ground truth a state
/// 0..4 at a distance in `[0, MAX_PLAN_M]`.
fn plan_implausible(
    layout: &TensorLayout,
    payload: &[f32],
    _rt: &aligndrive_config::runtime::RuntimeConfig,
) -> Option<u32> {
    use crate::monitor::all_within;
    let bad = Some(Validity::OUT_OF_RANGE);
    for name in [plan_names::WAYPOINTS, plan_names::FASTEST_WAYPOINTS] {
        match layout.tensor(payload, name) {
            Ok(t) if all_within(t, MAX_PLAN_M) => {}
            _ => return bad,
        }
    }
    let index_ok = |x: f32, n: usize| x >= 0.0 && x.fract() == 0.0 && (x as usize) < n;
    let codes = [
        (plan_names::NAV_COMMAND, 6),
        (plan_names::LIGHT_STATE, 4),
        (plan_names::MODE, usize::MAX),
        (plan_names::CANDIDATE, usize::MAX),
    ];
    for (name, n) in codes {
        match layout.tensor(payload, name) {
            Ok(t) if t.len() == 1 && index_ok(t[0], n) => {}
            _ => return bad,
        }
    }
    // The scene's light ground truth (record only): a state 0..4 and a distance >= 0.
    match layout.tensor(payload, plan_names::SCENE_LIGHT) {
        Ok(&[state, d]) if index_ok(state, 4) && (0.0..=MAX_PLAN_M).contains(&d) => None,
        _ => bad,
    }
}

/// Transforms points `[x, y]` of the ego (lidar: x right, y forward) frame at pose `from`
/// into the ego frame at pose `to` (poses `[x, y, yaw, _]` in the world). Public for process
/// replay, which re-runs the controller on the plan as control saw it.
pub fn reframe(src: &[f32], from: [f32; 4], to: &VehicleState, dst: &mut [f32]) {
    let m = EgoFrame::at(from[0], from[1], from[2]).into_frame(&EgoFrame::at(to.x, to.y, to.yaw));
    for (p, q) in src.chunks_exact(2).zip(dst.chunks_exact_mut(2)) {
        let r = m * Point2::new(p[0], p[1]);
        q[0] = r.x;
        q[1] = r.y;
    }
}

struct ControlState {
    layout: TensorLayout,
    traj: Vec<f32>,
    fastest: Vec<f32>,
    traj_now: Vec<f32>,
    fastest_now: Vec<f32>,
    command: u8,
    light_state: u8,
    /// The controller's output for the current plan (held between plans).
    last_out: Option<PidOutput>,
    plan_hdr: Option<FrameHeader>,
    last_plan_hdr: FrameHeader,
    vehicle: VehicleState,
    /// The accepted vehicle state's time on the pipeline clock (lockstep: simulation time).
    vehicle_sim_ns: u64,
    last_cmd_ns: u64,
}

/// Control: safe stop and the model's controller (`law`: the official agent's PID). The
/// controller steps once per fresh valid plan (the official agent steps it once per model
/// frame) on the plan re-expressed at the current pose; its output is held between plans.
/// Control publishes on every plan, on a missed plan deadline and on the control tick when no
/// command went out for a control period.
pub fn run_control(proc: &mut Process, law: &mut dyn ControlLaw) -> Result<(), ProcessError> {
    let clock = MonotonicClock;
    let plans = TensorSubscriber::new(&proc.ipc, Topic::Plan)?;
    let vehicle: FixedSubscriber<VehicleState> =
        FixedSubscriber::new(&proc.ipc, Topic::VehicleState)?;
    let publisher: FixedPublisher<ControlCommand> = FixedPublisher::new(&proc.ipc, Topic::Command)?;
    let rt = proc.cfg.runtime.clone();
    let mut safe = SafeStop::new(&rt.safe_stop);
    let mut monitor = InputMonitor::new(
        Stage::Longitudinal,
        rt.frame_hz,
        plans.qos(),
        proc.ipc.identity(),
    );
    let mut feedback = StateInput::new(
        &rt.vehicle,
        rt.vehicle_hz,
        vehicle.qos(),
        proc.ipc.identity(),
    );
    let mut live = crate::telemetry::LiveStats::new(&proc.ipc, &proc.cfg)?;
    let layout = plans.layout().clone();
    let tl = layout.get(plan_names::WAYPOINTS)?.len;
    let mut st = ControlState {
        layout,
        traj: vec![0.0; tl],
        fastest: vec![0.0; tl],
        traj_now: vec![0.0; tl],
        fastest_now: vec![0.0; tl],
        command: 3,
        light_state: 0,
        last_out: None,
        plan_hdr: None,
        last_plan_hdr: FrameHeader::default(),
        vehicle: VehicleState::default(),
        vehicle_sim_ns: 0,
        last_cmd_ns: 0,
    };
    // The safe stop's hold runs on the pipeline clock: under lockstep the simulation time
    // (the vehicle's), which only advances as the vehicle integrates, so a hold lasts
    // `hold_ms` of driving, not of waiting for a slow stage (late plans are caught by the
    // plan deadline, in wall time).
    let lockstep = rt.clock == ClockMode::Lockstep;
    let period_ns = (1e9 / f64::from(rt.control_hz)) as u64;
    let mut stats = LatencyStats::default();
    let mut degraded = 0u64;
    let mut failure = None;
    // SIGUSR1: an operator's release of a latched minimal-risk manoeuvre (policy `manual`).
    let release = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    signal_hook::flag::register(
        signal_hook::consts::SIGUSR1,
        std::sync::Arc::clone(&release),
    )
    .map_err(ProcessError::Signals)?;
    let mut mode = safe.mode();
    proc.set_state(ProcState::Ready)?;
    let stop = std::sync::Arc::clone(&proc.stop);
    let inputs: [&dyn Input; 2] = [&plans, &vehicle];
    let looped = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        EventLoop::run(&inputs, Some(period(rt.control_hz)), &stop, |wake| {
            let r = (|| {
                let now = clock.now_ns();
                let mut fresh = false;
                let mut step = false;
                match wake {
                    Wake::Data(0) => {
                        if let Some(s) = plans.receive_latest()? {
                            let h = *s.user_header();
                            // A repeated plan (duplicate, frozen producer) is counted, ignored.
                            if monitor.is_repeat(now, &h) {
                                return Ok(ControlFlow::Continue(()));
                            }
                            monitor.on_arrival(now, &h);
                            if st.layout.check(&h, s.payload().len()).is_err() {
                                monitor.flag_last(Validity::BAD_SHAPE);
                            } else if !all_finite(s.payload()) {
                                monitor.flag_last(Validity::NON_FINITE);
                            } else if let Some(bits) =
                                plan_implausible(&st.layout, s.payload(), &rt)
                            {
                                monitor.flag_last(bits);
                            }
                            st.last_plan_hdr = h;
                            if monitor.status(now).is_valid() {
                                let t = |name| st.layout.tensor(s.payload(), name);
                                st.traj.copy_from_slice(t(plan_names::WAYPOINTS)?);
                                st.fastest
                                    .copy_from_slice(t(plan_names::FASTEST_WAYPOINTS)?);
                                // Integers 0..6 and 0..4 (checked by `plan_implausible`).
                                st.command = t(plan_names::NAV_COMMAND)?[0] as u8;
                                st.light_state = t(plan_names::LIGHT_STATE)?[0] as u8;
                                st.last_out = None;
                                st.plan_hdr = Some(h);
                            }
                            fresh = true;
                            step = true;
                        }
                    }
                    Wake::Data(_) => {
                        let was_valid = feedback.status(now).is_valid();
                        while let Some(sample) = vehicle.receive()? {
                            let (h, v) = (*sample.user_header(), *sample.payload());
                            // A rejected state (non-finite, out of range, stale, future stamp,
                            // wrong schema, a re-send) is counted and never used; it does not
                            // keep the input alive either.
                            if feedback.on_sample(now, &h, &v).is_ok() {
                                st.vehicle = v;
                                st.vehicle_sim_ns = h.sim_time_ns;
                            }
                        }
                        // A feedback fault is acted on at once, not at the next tick.
                        step = was_valid && !feedback.status(now).is_valid();
                    }
                    Wake::Missed(1) => {
                        // No vehicle state: without feedback the command cannot be trusted.
                        feedback.monitor_mut().on_deadline_miss(now);
                        proc.health.deadline_misses += 1;
                        proc.health.last_deadline_miss_ns = now;
                        step = true;
                    }
                    Wake::ProducerDead(1) => {
                        feedback.monitor_mut().on_producer_dead();
                        step = true;
                    }
                    Wake::ProducerCreated(1) => feedback.monitor_mut().on_producer_created(),
                    Wake::Missed(0) => {
                        monitor.on_deadline_miss(now);
                        proc.health.deadline_misses += 1;
                        proc.health.last_deadline_miss_ns = now;
                        if proc.ipc.liveness(Stage::Longitudinal.name()) != Liveness::Alive {
                            monitor.on_producer_dead();
                        }
                        step = true;
                    }
                    Wake::ProducerDead(0) => {
                        monitor.on_producer_dead();
                        step = true;
                    }
                    Wake::ProducerCreated(0) => monitor.on_producer_created(),
                    Wake::Tick => {
                        step = now.saturating_sub(st.last_cmd_ns) + period_ns / 10 >= period_ns
                    }
                    _ => {}
                }
                if step {
                    let start = clock.now_ns();
                    // The vehicle state is an input like the plan: a missing, late, stale, dead
                    // or rejected state is a fault (the safe stop starts the MRM at once).
                    if release.swap(false, std::sync::atomic::Ordering::Relaxed) {
                        if safe.request_release() {
                            tracing::warn!(
                                mode = safe.mode().name(),
                                "operator release received (SIGUSR1)"
                            );
                        } else {
                            tracing::warn!(
                                mode = safe.mode().name(),
                                "operator release ignored: no minimal-risk manoeuvre to release"
                            );
                        }
                    }
                    let d = safe.step(
                        if lockstep { st.vehicle_sim_ns } else { now },
                        monitor.status(now),
                        feedback.status(now),
                        fresh,
                        st.vehicle.speed,
                    );
                    if d.mode != mode {
                        log_mode_change(mode, &d, &rt.safe_stop, st.vehicle.speed);
                        mode = d.mode;
                    }
                    if let Some(ph) = &st.plan_hdr {
                        reframe(&st.traj, ph.ego, &st.vehicle, &mut st.traj_now);
                        reframe(&st.fastest, ph.ego, &st.vehicle, &mut st.fastest_now);
                    }
                    let veh = &rt.vehicle;
                    let have = st.plan_hdr.is_some();
                    let following =
                        matches!(d.action, Action::FollowPlan | Action::FollowLastValid);
                    let mut law_step = ControlCommand::LAW_IDLE;
                    if following && have && st.last_out.is_none() {
                        let view = PlanView {
                            waypoints: &st.traj_now,
                            fastest_waypoints: &st.fastest_now,
                            command: st.command,
                            light_state: st.light_state,
                        };
                        law_step = ControlCommand::LAW_STEPPED;
                        match law.step(&view, st.vehicle.speed) {
                            Ok(out) => st.last_out = Some(out),
                            Err(e) => {
                                law_step = ControlCommand::LAW_REFUSED;
                                // Never a command from a refused input: brake (counted).
                                tracing::warn!(error = %e, "controller refused the plan; braking");
                                proc.health.published_invalid += 1;
                            }
                        }
                    }
                    let mut cmd = match (d.action, st.last_out) {
                        (Action::FollowPlan | Action::FollowLastValid, Some(out)) if have => {
                            command_from(out, veh)
                        }
                        (
                            Action::Decelerate {
                                accel,
                                steer_along_last,
                            },
                            _,
                        ) => {
                            // Steer as the controller last did on the valid plan; the manoeuvre
                            // sets the deceleration.
                            let steer = match st.last_out {
                                Some(o) if steer_along_last && st.vehicle.speed > 0.05 => o.steer,
                                _ => 0.0,
                            };
                            decelerate(accel, steer, veh)
                        }
                        _ => decelerate(rt.safe_stop.emergency_decel, 0.0, veh),
                    };
                    cmd.mode = d.mode as u32;
                    cmd.reason = d.reason;
                    cmd.plan_frame_id = st.last_plan_hdr.frame_id;
                    // What the controller saw, for process replay.
                    cmd.law_step = law_step;
                    cmd.vehicle = [st.vehicle.x, st.vehicle.y, st.vehicle.yaw, st.vehicle.speed];
                    if law_step != ControlCommand::LAW_IDLE {
                        cmd.law_plan_frame_id = st.plan_hdr.map_or(0, |h| h.frame_id);
                    }
                    sanitize(&mut cmd, veh, rt.safe_stop.emergency_decel);
                    let mut h = FrameHeader::new(Stage::Control, 0, now);
                    h.inherit(&st.last_plan_hdr);
                    h.validity = d.reason;
                    h.stage_start_ns[Stage::Control.index()] = start;
                    let end = clock.now_ns();
                    h.stage_end_ns[Stage::Control.index()] = end;
                    h.publish_time_ns = end;
                    publisher.publish(&h, cmd)?;
                    if fresh {
                        proc.sent(&h);
                        live.record(&st.last_plan_hdr, &h);
                    }
                    st.last_cmd_ns = now;
                    stats.record_ns(end - start);
                    proc.health.published += 1;
                    if d.mode != ControlMode::Nominal {
                        degraded += 1;
                        proc.health.published_invalid += 1;
                    }
                    proc.health.extra = degraded;
                    proc.health.extra_code = d.mode as u32;
                    proc.health.extra_reason = d.reason;
                    proc.health.process = stats.summary();
                }
                proc.health.inputs[0] = monitor.health(now);
                proc.health.inputs[1] = feedback.monitor().health(now);
                proc.health.n_inputs = 2;
                live.maybe_publish(now, false)?;
                proc.maybe_publish_health(now)?;
                Ok(ControlFlow::Continue(()))
            })();
            guarded(&mut failure, r)
        })
    }));
    // Every exit path that reaches here (a stop signal, a loop error, a panic) sends a final
    // stop command first; the vehicle applies it, then brakes on its own command timeout.
    final_stop(&publisher, &st, &rt, clock.now_ns());
    let looped = match looped {
        Ok(r) => r,
        Err(panic) => std::panic::resume_unwind(panic),
    };
    looped?;
    live.maybe_publish(clock.now_ns(), true)?;
    if let Some(e) = failure {
        return Err(e);
    }
    proc.set_state(ProcState::Stopping)?;
    Ok(())
}

/// Logs a mode change of control at WARN with its reason: which input (the plan or the
/// vehicle state) and which fault, or the evidence that ended the degraded mode.
fn log_mode_change(
    from: ControlMode,
    d: &crate::safe_stop::Decision,
    cfg: &aligndrive_config::runtime::SafeStopConfig,
    speed: f32,
) {
    let reason = Validity(d.reason).describe();
    if d.mode == ControlMode::Nominal {
        let why = if d.released {
            format!(
                "minimal-risk manoeuvre released ({:?} policy) after {} valid plans",
                cfg.release, cfg.release_valid_plans
            )
        } else {
            format!("{} consecutive valid plans", cfg.recover_valid_plans)
        };
        tracing::warn!(
            from = from.name(),
            to = "nominal",
            speed,
            "control mode change: {why}"
        );
    } else {
        let input = if d.feedback_fault {
            "vehicle_state"
        } else {
            "plan"
        };
        tracing::warn!(
            from = from.name(),
            to = d.mode.name(),
            input,
            fault = %reason,
            speed,
            "control mode change: {input} {reason}"
        );
    }
}

/// Control's last command on its way out: an emergency stop (a standstill brake when already
/// standing), so the vehicle never keeps a driving command after control is gone.
fn final_stop(
    publisher: &FixedPublisher<ControlCommand>,
    st: &ControlState,
    rt: &aligndrive_config::runtime::RuntimeConfig,
    now: u64,
) {
    let mut cmd = decelerate(rt.safe_stop.emergency_decel, 0.0, &rt.vehicle);
    cmd.mode = if st.vehicle.speed <= rt.safe_stop.standstill_speed {
        ControlMode::Standstill
    } else {
        ControlMode::EmergencyStop
    } as u32;
    cmd.reason = Validity::SHUTDOWN;
    cmd.plan_frame_id = st.last_plan_hdr.frame_id;
    let mut h = FrameHeader::new(Stage::Control, 0, now);
    h.inherit(&st.last_plan_hdr);
    h.validity = Validity::SHUTDOWN;
    h.publish_time_ns = now;
    match publisher.publish(&h, cmd) {
        Ok(_) => tracing::warn!(
            mode = ControlMode::from_code(cmd.mode).unwrap_or_default().name(),
            "control exiting: final stop command sent"
        ),
        Err(e) => tracing::error!(error = %e, "control exiting: the final stop command failed"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lockstep_grants_a_frame_per_answer_and_a_control_period_when_control_acts_alone() {
        let rt = aligndrive_config::runtime::RuntimeConfig {
            frame_hz: 10.0,
            control_hz: 20.0,
            ..Default::default()
        };
        let sim = SimPeriods::new(&rt);
        assert_eq!((sim.frame_ns, sim.control_ns), (100_000_000, 50_000_000));
        assert_eq!(sim.next_boundary(0), 100_000_000);
        assert_eq!(sim.next_boundary(150_000_000), 200_000_000);
        let mut plan_hdr = FrameHeader::new(Stage::Control, 0, 5);
        plan_hdr.stage_publish_ns[Stage::Longitudinal.index()] = 4;
        let cmd = |mode: ControlMode, frame: u64, reason: u32| ControlCommand {
            mode: mode as u32,
            plan_frame_id: frame,
            reason,
            ..ControlCommand::default()
        };
        let g = |h: &FrameHeader, c: ControlCommand, a| lockstep_grant(h, &c, a).until;
        // The first command on a new frame's plan, in any mode: the rest of the camera period.
        let first = lockstep_grant(&plan_hdr, &cmd(ControlMode::Init, 0, 0), None);
        assert_eq!((first.until, first.new_frame), (Grant::NextFrame, true));
        assert_eq!(
            g(
                &plan_hdr,
                cmd(ControlMode::Hold, 3, Validity::NON_FINITE),
                Some(2)
            ),
            Grant::NextFrame
        );
        // The same frame again (a tick): nothing while nominal or initialising ...
        assert_eq!(
            g(&plan_hdr, cmd(ControlMode::Nominal, 3, 0), Some(3)),
            Grant::None
        );
        // ... and no plan at all (start-up): nothing.
        let no_plan = FrameHeader::new(Stage::Control, 0, 5);
        assert_eq!(g(&no_plan, cmd(ControlMode::Init, 0, 0), None), Grant::None);
        // Control acting on its own: a hold on a late plan, any minimal-risk manoeuvre.
        let late = cmd(ControlMode::Hold, 3, Validity::LATE);
        assert_eq!(g(&plan_hdr, late, Some(3)), Grant::ControlPeriod);
        let bad = cmd(ControlMode::Hold, 3, Validity::NON_FINITE);
        assert_eq!(
            g(&plan_hdr, bad, Some(3)),
            Grant::None,
            "an invalid frame waits"
        );
        for m in [
            ControlMode::ComfortStop,
            ControlMode::EmergencyStop,
            ControlMode::Standstill,
        ] {
            assert_eq!(g(&no_plan, cmd(m, 0, 0), None), Grant::ControlPeriod);
        }
    }

    #[test]
    fn reframe_moves_points_with_the_ego() {
        // Ego moved 2 m forward along world +x without turning: a point 10 m ahead is 8 m ahead.
        let src = [0.0, 10.0, 1.0, 5.0];
        let mut dst = [0.0; 4];
        let to = VehicleState {
            x: 2.0,
            ..VehicleState::default()
        };
        reframe(&src, [0.0, 0.0, 0.0, 0.0], &to, &mut dst);
        assert!((dst[0]).abs() < 1e-5 && (dst[1] - 8.0).abs() < 1e-5);
        assert!((dst[2] - 1.0).abs() < 1e-5 && (dst[3] - 3.0).abs() < 1e-5);
    }

    #[test]
    fn a_plan_with_an_impossible_light_is_implausible() {
        let cfg =
            aligndrive_config::Config::from_toml_str(aligndrive_config::TINY_TOML, "tiny").unwrap();
        let layout = TensorLayout::plan(&cfg).unwrap();
        let mut p = vec![0.0f32; layout.len()];
        assert_eq!(plan_implausible(&layout, &p, &cfg.runtime), None);
        for bad in [[4.0, 10.0], [1.5, 10.0], [1.0, -1.0], [1.0, 2.0e3]] {
            layout
                .tensor_mut(&mut p, plan_names::SCENE_LIGHT)
                .unwrap()
                .copy_from_slice(&bad);
            assert_eq!(
                plan_implausible(&layout, &p, &cfg.runtime),
                Some(Validity::OUT_OF_RANGE),
                "{bad:?}"
            );
        }
        layout
            .tensor_mut(&mut p, plan_names::SCENE_LIGHT)
            .unwrap()
            .copy_from_slice(&[1.0, 35.0]);
        assert_eq!(plan_implausible(&layout, &p, &cfg.runtime), None);
    }
}
