//! The generic process loop of a tensor stage (perception, drive path, longitudinal):
//! wait → validate inputs (shape, age, validity, finiteness of what the stage reads) → loan →
//! compute into the sample → stamp → send. A stage is a small adapter implementing [`Stage`].
//!
//! The first input triggers processing and is always the newest sample (older queued ones are
//! dropped and counted as skipped: a camera does not wait for perception). The other inputs
//! are kept in a small ring (as many samples as the subscriber may borrow) and matched by
//! frame id, so a secondary input that runs one frame ahead still pairs correctly.

use std::collections::VecDeque;
use std::ops::ControlFlow;
use std::time::Duration;

use aligndrive_contracts::messages::{MAX_INPUTS, ProcState};
use aligndrive_contracts::{FrameHeader, TensorLayout, Topic, Validity};
use aligndrive_ipc::{
    EventLoop, Input, Liveness, TensorPublisher, TensorSample, TensorSubscriber, Wake,
};

use crate::clock::{Clock, MonotonicClock};
use crate::monitor::{InputMonitor, all_finite, all_within};

/// Largest magnitude a tensor stage accepts in what it reads: images are normalised, features
/// and coordinates (m) are far below it; a larger finite value is a corrupt sample.
pub const MAX_ABS_INPUT: f32 = 1.0e6;

/// What a stage knows about the frame it computes, from the trigger input's header.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameContext {
    /// Camera frame id.
    pub frame_id: u64,
    /// Capture time (ns) on the pipeline's clock (the header's `sim_time_ns`: CLOCK_MONOTONIC
    /// under `realtime`, the simulation time under `lockstep`), what temporal memory sees.
    pub sensor_time_ns: u64,
    /// Ego pose at capture: x, y, yaw, speed (world frame).
    pub ego: [f32; 4],
    /// Whether the stage may run its temporal update on this frame (ingest it into its
    /// instance banks / plan memory): true only when every input is valid. A stage computes
    /// on a late or stale input (its output is published invalid) but must learn nothing
    /// from it, so that the frame after an invalid one equals a run without that frame.
    pub learn: bool,
}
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
    /// Names of the tensors of input `k` the stage reads; the loop checks the `f32` ones for
    /// NaN, infinity and range before calling [`Stage::process`] (and skips the computation
    /// when one is not finite: a stage with temporal memory must never ingest NaN); `u8`
    /// tensors (camera pixels) have no invalid values.
    fn reads(&self, k: usize) -> &[&'static str];
    /// Computes the output payload in place from the input payloads (same order as
    /// [`Stage::inputs`]); `layouts` are the inputs' layouts, `out_layout` the output's.
    fn process(
        &mut self,
        ctx: &FrameContext,
        inputs: &[&[f32]],
        layouts: &[&TensorLayout],
        output: &mut [f32],
        out_layout: &TensorLayout,
    ) -> Result<(), StageError>;
    /// Runs the computation once on a neutral input before the stage reports ready, writing
    /// into `output` (a loaned sample that is never sent): the kernels' scratch grows and the
    /// shared chunk is touched at start-up, not on the first frame. Must leave no temporal
    /// memory behind. Default: nothing.
    fn warm_up(&mut self, output: &mut [f32], out_layout: &TensorLayout) -> Result<(), StageError> {
        let _ = (output, out_layout);
        Ok(())
    }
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
        .map(|(t, s)| {
            let producer = t.producer().unwrap_or(proc.stage);
            InputMonitor::new(producer, frame_hz, s.qos(), proc.ipc.identity())
        })
        .collect();
    let budget_ns = proc.cfg.runtime.stage_budgets()[proc.stage.index()].budget_ms * 1_000_000;
    // Secondary inputs: a ring of the newest samples, at most what a subscriber may borrow.
    let mut held: Vec<VecDeque<TensorSample>> = subs
        .iter()
        .map(|s| VecDeque::with_capacity(s.qos().borrowed.max(1)))
        .collect();
    let mut last_frame: Option<u64> = None;
    let mut skipped = 0u64;
    let mut stage_errors = 0u64;
    let mut stats_proc = LatencyStats::default();
    let mut stats_age = LatencyStats::default();
    let mut stats_e2e = LatencyStats::default();
    let mut failure: Option<ProcessError> = None;
    let inputs: Vec<&dyn Input> = subs.iter().map(|s| s as &dyn Input).collect();
    let tick = Duration::from_secs_f32(1.0 / proc.cfg.runtime.health_hz);
    let out_layout = publisher.layout().clone();
    {
        let t0 = clock.now_ns();
        let mut sample = publisher.loan()?;
        stage
            .warm_up(sample.payload_mut(), &out_layout)
            .map_err(|e| ProcessError::Stage {
                stage: proc.stage,
                detail: format!("warm-up failed: {e}"),
            })?;
        // Dropped unsent: the chunk goes back to the publisher.
        drop(sample);
        tracing::info!(stage = %proc.stage, ms = (clock.now_ns() - t0) / 1_000_000, "warmed up");
    }
    proc.set_state(ProcState::Ready)?;
    tracing::info!(stage = %proc.stage, "ready");

    let stop = std::sync::Arc::clone(&proc.stop);
    EventLoop::run(&inputs, Some(tick), &stop, |wake| {
        let now = clock.now_ns().saturating_add_signed(proc.clock_offset_ns);
        let step = (|| -> Result<(), ProcessError> {
            match wake {
                Wake::Data(0) => {
                    let Some(trigger) = subs[0].receive_latest()? else {
                        return Ok(());
                    };
                    let hdr = *trigger.user_header();
                    // A repeated frame id (duplicate, frozen producer) is counted and ignored.
                    if monitors[0].is_repeat(now, &hdr) {
                        return Ok(());
                    }
                    if let Some(prev) = last_frame {
                        skipped += hdr.frame_id.saturating_sub(prev + 1);
                    }
                    last_frame = Some(hdr.frame_id);
                    proc.health.extra = skipped;
                    monitors[0].on_arrival(now, &hdr);
                    if subs[0]
                        .layout()
                        .check(&hdr, trigger.payload().len())
                        .is_err()
                    {
                        monitors[0].flag_last(Validity::BAD_SHAPE);
                    }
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
                        &mut stage_errors,
                    )?;
                }
                Wake::Data(k) => {
                    let ring = &mut held[k];
                    let cap = ring.capacity().max(1);
                    loop {
                        // Free a slot first: the subscriber may borrow only `cap` samples.
                        if ring.len() >= cap {
                            ring.pop_front();
                        }
                        let Some(sample) = subs[k].receive()? else {
                            break;
                        };
                        let hdr = *sample.user_header();
                        // A repeated frame (duplicate, frozen producer) is counted and not
                        // kept: it would push the frame the trigger needs out of the ring.
                        if monitors[k].is_repeat(now, &hdr) {
                            continue;
                        }
                        monitors[k].on_arrival(now, &hdr);
                        if subs[k]
                            .layout()
                            .check(&hdr, sample.payload().len())
                            .is_err()
                        {
                            monitors[k].flag_last(Validity::BAD_SHAPE);
                        }
                        ring.push_back(sample);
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
    held: &[VecDeque<TensorSample>],
    trigger: &TensorSample,
    publisher: &mut TensorPublisher,
    out_layout: &TensorLayout,
    budget_ns: u64,
    now: u64,
    stats_proc: &mut LatencyStats,
    stats_age: &mut LatencyStats,
    stats_e2e: &mut LatencyStats,
    stage_errors: &mut u64,
) -> Result<(), ProcessError> {
    let clock = MonotonicClock;
    let th = *trigger.user_header();
    let mut validity = monitors[0].status(now);
    // An input its producer did not compute holds another frame's values: never computed on.
    let mut upstream_skipped = th.validity & Validity::NOT_COMPUTED != 0;
    // Secondary inputs must belong to the same frame.
    let empty: &[f32] = &[];
    let mut payloads: [&[f32]; MAX_INPUTS] = [empty; MAX_INPUTS];
    let mut layouts: [&TensorLayout; MAX_INPUTS] = [subs[0].layout(); MAX_INPUTS];
    let mut shapes_ok = subs[0].layout().check(&th, trigger.payload().len()).is_ok();
    payloads[0] = trigger.payload();
    for k in 1..subs.len() {
        layouts[k] = subs[k].layout();
        match held[k]
            .iter()
            .rev()
            .find(|s| s.user_header().frame_id == th.frame_id)
        {
            Some(s) => {
                payloads[k] = s.payload();
                shapes_ok &= layouts[k].check(s.user_header(), s.payload().len()).is_ok();
                // The monitor's status is the newest sample's; the matched one may be older
                // but is judged by its own header.
                validity.set(s.user_header().validity().inherited().0);
                upstream_skipped |= s.user_header().validity & Validity::NOT_COMPUTED != 0;
                let mut st = monitors[k].status(now);
                st.0 &= !(Validity::INVALID_INPUT | Validity::NON_FINITE | Validity::BAD_SHAPE);
                validity.set(st.0);
                if now.saturating_sub(s.user_header().sensor_time_ns)
                    > subs[k]
                        .qos()
                        .max_age
                        .map_or(u64::MAX, |d| d.as_nanos() as u64)
                {
                    validity.set(Validity::STALE);
                }
            }
            None => validity.set(Validity::MISSING_INPUT | monitors[k].status(now).0),
        }
    }
    if !shapes_ok {
        validity.set(Validity::BAD_SHAPE);
    }
    // Finiteness and range of exactly the tensors the stage reads (one vectorised pass
    // each); a bad input is counted as rejected on its own monitor.
    let mut finite = true;
    if shapes_ok {
        for k in 0..subs.len() {
            if payloads[k].is_empty() {
                continue;
            }
            let mut bad = 0u32;
            for name in stage.reads(k) {
                // `u8` tensors (camera pixels) have no invalid values; every `f32` one is
                // checked.
                let float = layouts[k]
                    .get(name)
                    .is_ok_and(|s| s.dtype == aligndrive_contracts::Dtype::F32);
                if !float {
                    continue;
                }
                if let Ok(t) = layouts[k].tensor(payloads[k], name) {
                    if !all_finite(t) {
                        bad |= Validity::NON_FINITE;
                    } else if !all_within(t, MAX_ABS_INPUT) {
                        bad |= Validity::OUT_OF_RANGE;
                    }
                }
            }
            if bad != 0 {
                finite = false;
                validity.set(bad);
                monitors[k].flag_last(bad);
            }
        }
    }
    let mut sample = publisher.loan()?;
    let start = clock.now_ns();
    let mut hdr = FrameHeader::new(proc.stage, th.frame_id, th.sensor_time_ns);
    out_layout.declare(&mut hdr);
    hdr.inherit(&th);
    hdr.validity |= validity.0;
    hdr.stage_start_ns[proc.stage.index()] = start;
    let complete = (0..subs.len()).all(|k| !payloads[k].is_empty());
    if shapes_ok && finite && complete && !upstream_skipped {
        let ctx = FrameContext {
            frame_id: th.frame_id,
            sensor_time_ns: th.sim_time_ns,
            ego: th.ego,
            learn: validity.is_valid(),
        };
        // The header says whether the stage ran its temporal update (replay reads it).
        hdr.learn = u32::from(ctx.learn);
        if let Err(e) = stage.process(
            &ctx,
            &payloads[..subs.len()],
            &layouts[..subs.len()],
            sample.payload_mut(),
            out_layout,
        ) {
            hdr.validity |= Validity::STAGE_ERROR | Validity::NOT_COMPUTED;
            if *stage_errors == 0 {
                // Once per process (no logging per frame); the invalid count is in the health.
                tracing::warn!(stage = %proc.stage, frame = th.frame_id, error = %e, "stage failed");
            }
            *stage_errors += 1;
        }
    } else {
        // Nothing was computed: the payload holds an older frame's values, marked invalid
        // and not computed, so that no consumer computes on it either.
        hdr.validity |= Validity::NOT_COMPUTED;
        if !complete {
            hdr.validity |= Validity::MISSING_INPUT;
        }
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
    proc.sent(&hdr);
    stats_proc.record_ns(end - start);
    stats_age.record_ns(start.saturating_sub(th.sensor_time_ns));
    stats_e2e.record_ns(end.saturating_sub(th.sensor_time_ns));
    proc.health.published += 1;
    // The last frame id this stage published (low 32 bits): the launcher drains on it.
    proc.health.extra_code = th.frame_id as u32;
    if hdr.validity != 0 {
        proc.health.published_invalid += 1;
    }
    Ok(())
}
