//! The generic process loop of a tensor stage (perception, drive path, longitudinal):
//! wait → validate inputs (shape, age, validity) → loan → compute into the sample → stamp →
//! send. A stage is a small adapter implementing [`Stage`].

use std::ops::ControlFlow;
use std::time::Duration;

use aligndrive_contracts::messages::{MAX_INPUTS, ProcState};
use aligndrive_contracts::{FrameHeader, TensorLayout, Topic, Validity};
use aligndrive_ipc::{
    EventLoop, Input, Liveness, TensorPublisher, TensorSample, TensorSubscriber, Wake,
};

use crate::clock::{Clock, MonotonicClock};
use crate::monitor::{InputMonitor, all_finite};
use crate::process::{Process, ProcessError};
use crate::stats::LatencyStats;

/// A failure inside a stage's computation (the output is sent marked invalid).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct StageError(pub String);

/// The compute of one pipeline stage, without any IPC.
pub trait Stage {
    /// Topics consumed; the first one triggers processing, the others are matched by frame id.
    fn inputs(&self) -> &[Topic];
    /// The topic produced.
    fn output(&self) -> Topic;
    /// Computes the output payload in place from the input payloads (same order as
    /// [`Stage::inputs`]); `layouts` are the inputs' layouts, `out_layout` the output's.
    fn process(
        &mut self,
        inputs: &[&[f32]],
        layouts: &[&TensorLayout],
        output: &mut [f32],
        out_layout: &TensorLayout,
    ) -> Result<(), StageError>;
}

/// Runs `stage` until a stop is requested.
pub fn run_tensor_stage<S: Stage>(proc: &mut Process, stage: &mut S) -> Result<(), ProcessError> {
    let clock = MonotonicClock;
    let topics: Vec<Topic> = stage.inputs().to_vec();
    assert!(
        !topics.is_empty() && topics.len() <= MAX_INPUTS,
        "a stage has 1..={MAX_INPUTS} inputs"
    );
    let subs = topics
        .iter()
        .map(|t| TensorSubscriber::new(&proc.ipc, *t))
        .collect::<Result<Vec<_>, _>>()?;
    let mut publisher = TensorPublisher::new(&proc.ipc, stage.output())?;
    let frame_hz = proc.cfg.runtime.frame_hz;
    let mut monitors: Vec<InputMonitor> = topics
        .iter()
        .zip(&subs)
        .map(|(t, s)| InputMonitor::new(t.producer().unwrap_or(proc.stage), frame_hz, s.qos()))
        .collect();
    let budget_ns = proc.cfg.runtime.stage_budgets()[proc.stage.index()].budget_ms * 1_000_000;
    let mut held: Vec<Option<TensorSample>> = (0..subs.len()).map(|_| None).collect();
    let mut stats_proc = LatencyStats::default();
    let mut stats_age = LatencyStats::default();
    let mut stats_e2e = LatencyStats::default();
    let mut failure: Option<ProcessError> = None;
    let inputs: Vec<&dyn Input> = subs.iter().map(|s| s as &dyn Input).collect();
    let tick = Duration::from_secs_f32(1.0 / proc.cfg.runtime.health_hz);
    let out_layout = publisher.layout().clone();
    proc.set_state(ProcState::Ready)?;
    tracing::info!(stage = %proc.stage, "ready");

    let stop = std::sync::Arc::clone(&proc.stop);
    EventLoop::run(&inputs, Some(tick), &stop, |wake| {
        let now = clock.now_ns();
        let step = (|| -> Result<(), ProcessError> {
            match wake {
                Wake::Data(k) => {
                    let Some(sample) = subs[k].receive_latest()? else {
                        return Ok(());
                    };
                    let hdr = *sample.user_header();
                    monitors[k].on_arrival(now, &hdr);
                    if subs[k]
                        .layout()
                        .check(&hdr, sample.payload().len())
                        .is_err()
                    {
                        monitors[k].flag_last(Validity::BAD_SHAPE);
                    }
                    held[k] = Some(sample);
                    if k == 0 {
                        let Some(trigger) = held[0].take() else {
                            return Ok(());
                        };
                        process_frame(
                            proc,
                            stage,
                            &subs,
                            &mut monitors,
                            &held,
                            &trigger,
                            &mut publisher,
                            &out_layout,
                            budget_ns,
                            now,
                            &mut stats_proc,
                            &mut stats_age,
                            &mut stats_e2e,
                        )?;
                    }
                }
                Wake::Missed(k) => {
                    monitors[k].on_deadline_miss(now);
                    proc.health.deadline_misses += 1;
                    proc.health.last_deadline_miss_ns = now;
                    if proc.ipc.liveness(monitors[k].producer().name()) != Liveness::Alive {
                        monitors[k].on_producer_dead();
                    }
                }
                Wake::ProducerDead(k) => monitors[k].on_producer_dead(),
                Wake::ProducerCreated(k) => monitors[k].on_producer_created(),
                Wake::ProducerDropped(_) | Wake::Tick => {}
            }
            for (i, m) in monitors.iter().enumerate() {
                proc.health.inputs[i] = m.health(now);
            }
            proc.health.n_inputs = monitors.len() as u32;
            proc.health.process = stats_proc.summary();
            proc.health.input_age = stats_age.summary();
            proc.health.end_to_end = stats_e2e.summary();
            proc.maybe_publish_health(now)
        })();
        match step {
            Ok(()) => ControlFlow::Continue(()),
            Err(e) => {
                failure = Some(e);
                ControlFlow::Break(())
            }
        }
    })?;
    if let Some(e) = failure {
        return Err(e);
    }
    proc.set_state(ProcState::Stopping)?;
    tracing::info!(stage = %proc.stage, "stopping");
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn process_frame<S: Stage>(
    proc: &mut Process,
    stage: &mut S,
    subs: &[TensorSubscriber],
    monitors: &mut [InputMonitor],
    held: &[Option<TensorSample>],
    trigger: &TensorSample,
    publisher: &mut TensorPublisher,
    out_layout: &TensorLayout,
    budget_ns: u64,
    now: u64,
    stats_proc: &mut LatencyStats,
    stats_age: &mut LatencyStats,
    stats_e2e: &mut LatencyStats,
) -> Result<(), ProcessError> {
    let clock = MonotonicClock;
    let th = *trigger.user_header();
    let mut validity = monitors[0].status(now);
    // Secondary inputs must belong to the same frame.
    let empty: &[f32] = &[];
    let mut payloads: [&[f32]; MAX_INPUTS] = [empty; MAX_INPUTS];
    let mut layouts: [&TensorLayout; MAX_INPUTS] = [subs[0].layout(); MAX_INPUTS];
    payloads[0] = trigger.payload();
    for k in 1..subs.len() {
        layouts[k] = subs[k].layout();
        match &held[k] {
            Some(s) if s.user_header().frame_id == th.frame_id => {
                payloads[k] = s.payload();
                validity.set(monitors[k].status(now).0);
            }
            Some(s) => {
                payloads[k] = s.payload();
                validity.set(Validity::MISSING_INPUT | monitors[k].status(now).0);
            }
            None => validity.set(Validity::MISSING_INPUT),
        }
    }
    let shapes_ok = (0..subs.len()).all(|k| payloads[k].len() == layouts[k].len());
    let mut sample = publisher.loan()?;
    let start = clock.now_ns();
    let mut hdr = FrameHeader::new(proc.stage, th.frame_id, th.sensor_time_ns);
    out_layout.declare(&mut hdr);
    hdr.inherit(&th);
    hdr.validity |= validity.0;
    hdr.stage_start_ns[proc.stage.index()] = start;
    if shapes_ok {
        if let Err(e) = stage.process(
            &payloads[..subs.len()],
            &layouts[..subs.len()],
            sample.payload_mut(),
            out_layout,
        ) {
            hdr.validity |= Validity::STAGE_ERROR;
            tracing::warn!(stage = %proc.stage, frame = th.frame_id, error = %e, "stage failed");
        }
    } else {
        hdr.validity |= Validity::BAD_SHAPE;
    }
    if !all_finite(sample.payload()) {
        hdr.validity |= Validity::NON_FINITE;
    }
    let end = clock.now_ns();
    if end - start > budget_ns {
        hdr.validity |= Validity::LATE;
    }
    hdr.stage_end_ns[proc.stage.index()] = end;
    hdr.publish_time_ns = clock.now_ns();
    *sample.user_header_mut() = hdr;
    publisher.send(sample)?;
    stats_proc.record_ns(end - start);
    stats_age.record_ns(start.saturating_sub(th.sensor_time_ns));
    stats_e2e.record_ns(end.saturating_sub(th.sensor_time_ns));
    proc.health.published += 1;
    if hdr.validity != 0 {
        proc.health.published_invalid += 1;
    }
    Ok(())
}
