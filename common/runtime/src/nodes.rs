//! The loops of the processes that need no model: sensor, control and vehicle.

use std::ops::ControlFlow;
use std::time::Duration;

use aligndrive_config::runtime::FrameSource;
use aligndrive_contracts::layout::plan as plan_names;
use aligndrive_contracts::messages::{ControlCommand, ControlMode, ProcState, VehicleState};
use aligndrive_contracts::{FrameHeader, Stage, TensorLayout, Topic, Validity};
use aligndrive_ipc::{
    EventLoop, FixedPublisher, FixedSubscriber, Input, Liveness, TensorPublisher, TensorSubscriber,
    Wake,
};

use crate::clock::{Clock, MonotonicClock};
use crate::control::{PathFollower, command_from, decelerate, sanitize};
use crate::monitor::{InputMonitor, all_finite};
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

/// The sensor: publishes `frames` frames (unlimited when `None`) at `frame_hz`, rendered by
/// the synthetic scene (or copied from a replay) straight into the loaned sample, with the
/// vehicle's latest pose. Returns after the last frame.
pub fn run_sensor(proc: &mut Process, frames: Option<u64>) -> Result<(), ProcessError> {
    let clock = MonotonicClock;
    let mut publisher = TensorPublisher::new(&proc.ipc, Topic::Frame)?;
    let vehicle: FixedSubscriber<VehicleState> =
        FixedSubscriber::new(&proc.ipc, Topic::VehicleState)?;
    let scene = SyntheticScene::new(&proc.cfg)?;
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
    let mut stats = LatencyStats::default();
    let mut failure = None;
    proc.set_state(ProcState::Ready)?;
    tracing::info!(frames = ?frames, "sensor ready");
    let stop = std::sync::Arc::clone(&proc.stop);
    EventLoop::run(
        &[],
        Some(period(proc.cfg.runtime.frame_hz)),
        &stop,
        |_wake| {
            let r = (|| {
                if frames.is_some_and(|n| frame_id >= n) {
                    return Ok(ControlFlow::Break(()));
                }
                if let Some((_, s)) = vehicle.latest()? {
                    ego = s;
                }
                let start = clock.now_ns();
                let mut sample = publisher.loan()?;
                match &replay {
                    Some(r) => r.frame_into(frame_id as usize, sample.payload_mut()),
                    None => scene.render(frame_id, &ego, sample.payload_mut())?,
                }
                let end = clock.now_ns();
                let h = sample.user_header_mut();
                let declared = *h;
                *h = FrameHeader::new(Stage::Sensor, frame_id, start);
                h.n_tensors = declared.n_tensors;
                h.layout_id = declared.layout_id;
                h.tensors = declared.tensors;
                h.ego = [ego.x, ego.y, ego.yaw, ego.speed];
                h.stage_start_ns[0] = start;
                h.stage_end_ns[0] = end;
                h.publish_time_ns = clock.now_ns();
                publisher.send(sample)?;
                stats.record_ns(end - start);
                frame_id += 1;
                proc.health.published = frame_id;
                proc.health.process = stats.summary();
                proc.maybe_publish_health(end)?;
                Ok(ControlFlow::Continue(()))
            })();
            guarded(&mut failure, r)
        },
    )?;
    if let Some(e) = failure {
        return Err(e);
    }
    tracing::info!(frames = frame_id, "sensor done");
    proc.set_state(ProcState::Stopping)?;
    Ok(())
}

/// The simulated vehicle: integrates the kinematic bicycle at `vehicle_hz` under the latest
/// command (full brake when none came within `command_timeout_ms`) and publishes its state.
pub fn run_vehicle(proc: &mut Process) -> Result<(), ProcessError> {
    let clock = MonotonicClock;
    let commands: FixedSubscriber<ControlCommand> =
        FixedSubscriber::new(&proc.ipc, Topic::Command)?;
    let publisher: FixedPublisher<VehicleState> =
        FixedPublisher::new(&proc.ipc, Topic::VehicleState)?;
    let vcfg = proc.cfg.runtime.vehicle.clone();
    let mut car = Bicycle::new(&vcfg);
    let timeout_ns = vcfg.command_timeout_ms * 1_000_000;
    let mut last: Option<(u64, FrameHeader, ControlCommand)> = None;
    let mut last_step = clock.now_ns();
    let mut monitor =
        InputMonitor::new(Stage::Control, proc.cfg.runtime.control_hz, commands.qos());
    let mut failure = None;
    proc.set_state(ProcState::Ready)?;
    let stop = std::sync::Arc::clone(&proc.stop);
    let inputs: [&dyn Input; 1] = [&commands];
    EventLoop::run(
        &inputs,
        Some(period(proc.cfg.runtime.vehicle_hz)),
        &stop,
        |wake| {
            let r = (|| {
                let now = clock.now_ns();
                match wake {
                    Wake::Data(_) => {
                        if let Some((h, c)) = commands.latest()? {
                            monitor.on_arrival(now, &h);
                            last = Some((now, h, c));
                        }
                    }
                    Wake::Missed(_) => {
                        monitor.on_deadline_miss(now);
                        proc.health.deadline_misses += 1;
                        proc.health.last_deadline_miss_ns = now;
                    }
                    Wake::Tick => {
                        let dt = (now - last_step) as f32 * 1e-9;
                        last_step = now;
                        let cmd = last
                            .as_ref()
                            .filter(|(t, _, _)| now - t <= timeout_ns)
                            .map(|(_, _, c)| c);
                        car.step(cmd, dt.min(0.1));
                        let mut h = FrameHeader::new(Stage::Vehicle, 0, now);
                        if let Some((_, ch, _)) = &last {
                            h.inherit(ch);
                            h.sensor_time_ns = now;
                            h.validity = 0;
                        }
                        let s = *car.state();
                        h.ego = [s.x, s.y, s.yaw, s.speed];
                        h.stage_start_ns[Stage::Vehicle.index()] = now;
                        h.stage_end_ns[Stage::Vehicle.index()] = clock.now_ns();
                        h.publish_time_ns = clock.now_ns();
                        publisher.publish(&h, s)?;
                        proc.health.published += 1;
                    }
                    _ => {}
                }
                proc.health.inputs[0] = monitor.health(now);
                proc.health.n_inputs = 1;
                proc.maybe_publish_health(now)?;
                Ok(ControlFlow::Continue(()))
            })();
            guarded(&mut failure, r)
        },
    )?;
    if let Some(e) = failure {
        return Err(e);
    }
    proc.set_state(ProcState::Stopping)?;
    Ok(())
}

/// Transforms points `[x, y]` of the ego (lidar: x right, y forward) frame at pose `from`
/// into the ego frame at pose `to` (poses `[x, y, yaw, _]` in the world).
fn reframe(src: &[f32], from: [f32; 4], to: &VehicleState, dst: &mut [f32]) {
    let (s0, c0) = from[2].sin_cos();
    let (s1, c1) = to.yaw.sin_cos();
    for (p, q) in src.chunks_exact(2).zip(dst.chunks_exact_mut(2)) {
        // world = origin + x·right + y·forward, right = (sin, −cos), forward = (cos, sin)
        let wx = from[0] + p[0] * s0 + p[1] * c0;
        let wy = from[1] - p[0] * c0 + p[1] * s0;
        let (dx, dy) = (wx - to.x, wy - to.y);
        q[0] = dx * s1 - dy * c1;
        q[1] = dx * c1 + dy * s1;
    }
}

struct ControlState {
    layout: TensorLayout,
    profile: Vec<f32>,
    zero_profile: Vec<f32>,
    traj: Vec<f32>,
    path: Vec<f32>,
    traj_now: Vec<f32>,
    path_now: Vec<f32>,
    plan_hdr: Option<FrameHeader>,
    last_plan_hdr: FrameHeader,
    vehicle: VehicleState,
    last_cmd_ns: u64,
}

/// Control: safe stop and PID (`follower`, the model's controller). Steps on every plan, on a
/// missed plan deadline and on the control tick when no command went out for a control period.
pub fn run_control(
    proc: &mut Process,
    follower: &mut dyn PathFollower,
) -> Result<(), ProcessError> {
    let clock = MonotonicClock;
    let plans = TensorSubscriber::new(&proc.ipc, Topic::Plan)?;
    let vehicle: FixedSubscriber<VehicleState> =
        FixedSubscriber::new(&proc.ipc, Topic::VehicleState)?;
    let publisher: FixedPublisher<ControlCommand> = FixedPublisher::new(&proc.ipc, Topic::Command)?;
    let rt = proc.cfg.runtime.clone();
    let mut safe = SafeStop::new(&rt.safe_stop);
    let mut monitor = InputMonitor::new(Stage::Longitudinal, rt.frame_hz, plans.qos());
    let layout = plans.layout().clone();
    let tl = layout.get(plan_names::TRAJECTORY)?.len;
    let pl = layout.get(plan_names::SELECTED_PATH)?.len;
    let sl = layout.get(plan_names::SELECTED_PROFILE)?.len;
    let mut st = ControlState {
        layout,
        profile: vec![0.0; sl],
        zero_profile: vec![0.0; sl],
        traj: vec![0.0; tl],
        path: vec![0.0; pl],
        traj_now: vec![0.0; tl],
        path_now: vec![0.0; pl],
        plan_hdr: None,
        last_plan_hdr: FrameHeader::default(),
        vehicle: VehicleState::default(),
        last_cmd_ns: 0,
    };
    let period_ns = (1e9 / f64::from(rt.control_hz)) as u64;
    let mut stats = LatencyStats::default();
    let mut degraded = 0u64;
    let mut failure = None;
    proc.set_state(ProcState::Ready)?;
    let stop = std::sync::Arc::clone(&proc.stop);
    let inputs: [&dyn Input; 2] = [&plans, &vehicle];
    EventLoop::run(&inputs, Some(period(rt.control_hz)), &stop, |wake| {
        let r = (|| {
            let now = clock.now_ns();
            let mut fresh = false;
            let mut step = false;
            match wake {
                Wake::Data(0) => {
                    if let Some(s) = plans.receive_latest()? {
                        let h = *s.user_header();
                        monitor.on_arrival(now, &h);
                        if st.layout.check(&h, s.payload().len()).is_err() {
                            monitor.flag_last(Validity::BAD_SHAPE);
                        } else if !all_finite(s.payload()) {
                            monitor.flag_last(Validity::NON_FINITE);
                        }
                        st.last_plan_hdr = h;
                        if monitor.status(now).is_valid() {
                            st.traj.copy_from_slice(
                                st.layout.tensor(s.payload(), plan_names::TRAJECTORY)?,
                            );
                            st.path.copy_from_slice(
                                st.layout.tensor(s.payload(), plan_names::SELECTED_PATH)?,
                            );
                            st.profile.copy_from_slice(
                                st.layout
                                    .tensor(s.payload(), plan_names::SELECTED_PROFILE)?,
                            );
                            st.plan_hdr = Some(h);
                        }
                        fresh = true;
                        step = true;
                    }
                }
                Wake::Data(_) => {
                    if let Some((_, v)) = vehicle.latest()? {
                        st.vehicle = v;
                    }
                }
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
                let plan_status = monitor.status(now);
                let d = safe.step(now, plan_status, fresh, st.vehicle.speed);
                if let Some(ph) = &st.plan_hdr {
                    reframe(&st.traj, ph.ego, &st.vehicle, &mut st.traj_now);
                    reframe(&st.path, ph.ego, &st.vehicle, &mut st.path_now);
                }
                let veh = &rt.vehicle;
                let have = st.plan_hdr.is_some();
                let mut cmd = match d.action {
                    Action::FollowPlan | Action::FollowLastValid if have => command_from(
                        follower.step(&st.profile, &st.path_now, st.vehicle.speed),
                        veh,
                    ),
                    Action::Decelerate {
                        accel,
                        steer_along_last,
                    } => {
                        // Steer along the last valid path; the controller's speed output is
                        // ignored (the manoeuvre sets the deceleration).
                        let steer = if steer_along_last && have && st.vehicle.speed > 0.05 {
                            follower
                                .step(&st.zero_profile, &st.path_now, st.vehicle.speed)
                                .steer
                        } else {
                            0.0
                        };
                        decelerate(accel, steer, veh)
                    }
                    _ => decelerate(rt.safe_stop.emergency_decel, 0.0, veh),
                };
                cmd.mode = d.mode as u32;
                cmd.reason = d.reason;
                cmd.plan_frame_id = st.last_plan_hdr.frame_id;
                sanitize(&mut cmd, veh, rt.safe_stop.emergency_decel);
                let mut h = FrameHeader::new(Stage::Control, 0, now);
                h.inherit(&st.last_plan_hdr);
                h.validity = d.reason;
                h.stage_start_ns[Stage::Control.index()] = start;
                let end = clock.now_ns();
                h.stage_end_ns[Stage::Control.index()] = end;
                h.publish_time_ns = end;
                publisher.publish(&h, cmd)?;
                st.last_cmd_ns = now;
                stats.record_ns(end - start);
                proc.health.published += 1;
                if d.mode != ControlMode::Nominal {
                    degraded += 1;
                    proc.health.published_invalid += 1;
                }
                proc.health.extra = degraded;
                proc.health.extra_code = d.mode as u32;
                proc.health.process = stats.summary();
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
