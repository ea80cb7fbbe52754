//! Process replay (openpilot's process_replay): one stage's own code re-run on the inputs a
//! recording holds, in recorded order and in lockstep (no sensor, no clock), its outputs
//! compared with the recorded ones tensor by tensor (`aligndrive_record::Comparison`).
//!
//! The stages keep temporal state (the drive path's plan history, the longitudinal stage's
//! creep tracker, the controller's windows), so a replay always starts at the start of the
//! recording, warms the stage up as its process does, and feeds it exactly the frames the
//! stage computed in the run: those whose recorded output is not marked `NOT_COMPUTED`.
//!
//! * drive path: features in, paths out (needs `--record-features`);
//! * longitudinal: paths and the same frame's features in, plan out (needs
//!   `--record-features`); a run with `--scenario` is replayed without it and differs;
//! * control: the official controller stepped on every plan it stepped on in the run, at the
//!   vehicle state it used (both carried by each command: `law_step`, `law_plan_frame_id`,
//!   `vehicle`); the command's five values are compared. The safe stop's decisions depend on
//!   arrival times and are not replayed.

use std::collections::{BTreeMap, HashMap};

use aligndrive_config::Config;
use aligndrive_contracts::layout::plan as plan_names;
use aligndrive_contracts::messages::{ControlCommand, VehicleState};
use aligndrive_contracts::{FrameHeader, SCHEMA_VERSION, TensorLayout, Topic, Validity};
use aligndrive_record::{Comparison, RecordedMessage, Recording, Tolerance};
use aligndrive_runtime::Stage as _;
use aligndrive_runtime::control::{ControlLaw, PlanView, command_from, sanitize};
use aligndrive_runtime::stage::FrameContext;

use crate::stages::{DrivePathStage, LongitudinalStage};

/// The stage to replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ReplayStage {
    /// The drive-path head.
    #[value(name = "drive_path")]
    DrivePath,
    /// The longitudinal head and the selection.
    Longitudinal,
    /// The controller.
    Control,
}

impl ReplayStage {
    /// The topics the replay reads from the recording (inputs and the recorded output).
    pub fn topics(self) -> &'static [Topic] {
        match self {
            ReplayStage::DrivePath => &[Topic::Features, Topic::Paths],
            ReplayStage::Longitudinal => &[Topic::Paths, Topic::Features, Topic::Plan],
            ReplayStage::Control => &[Topic::Plan, Topic::Command],
        }
    }
}

/// What a replay found.
#[derive(Debug)]
pub struct ReplayReport {
    /// Per tensor (or command field) differences.
    pub comparison: Comparison,
    /// Recorded outputs the stage did not compute in the run (also not computed here).
    pub not_computed: u64,
    /// Commands whose controller did not step (held outputs and safe stops; not compared).
    pub idle: u64,
}

/// The stage's `FrameContext` of a frame: frame id, time and ego pose from the trigger
/// input's header, `learn` from the recorded output's header (whether the stage ran its
/// temporal update on it in the run). A header of another schema, or a `learn` other than
/// 0 / 1, is refused.
fn context(trigger: &FrameHeader, output: &FrameHeader) -> anyhow::Result<FrameContext> {
    for h in [trigger, output] {
        anyhow::ensure!(
            h.schema_version == SCHEMA_VERSION,
            "frame {}: a recorded header of schema {}, this build reads {SCHEMA_VERSION}: \
             replay with the build that recorded it",
            h.frame_id,
            h.schema_version
        );
    }
    anyhow::ensure!(
        output.learn <= 1,
        "frame {}: the recorded output's header has learn = {} (0 or 1 expected): a corrupt \
         recording",
        output.frame_id,
        output.learn
    );
    Ok(FrameContext {
        frame_id: trigger.frame_id,
        sensor_time_ns: trigger.sensor_time_ns,
        ego: trigger.ego,
        learn: output.learned(),
    })
}

/// Refuses a recording the replay cannot trust: a later part of a rotated recording, a
/// missing topic, or dropped samples of a topic the stage reads or writes.
pub fn check_recording(rec: &Recording, stage: ReplayStage) -> anyhow::Result<()> {
    let (counts, part, complete) = rec.counts()?;
    anyhow::ensure!(
        part == 0,
        "{} is part {part} of a rotated recording: replay starts at the start (the stages \
         keep temporal state); pass the first part",
        rec.path().display()
    );
    for t in stage.topics() {
        let Some(c) = counts.get(t.key()) else {
            anyhow::bail!(
                "{} has no {} channel: record with {}",
                rec.path().display(),
                t.key(),
                if *t == Topic::Features {
                    "`--record-features`"
                } else {
                    "a recorder that writes it"
                }
            );
        };
        let dropped = c.get("dropped_queue").copied().unwrap_or(0)
            + c.get("dropped_limit").copied().unwrap_or(0);
        anyhow::ensure!(
            dropped == 0 || (!complete && c.get("written").copied().unwrap_or(0) > 0),
            "{}: {dropped} samples of {} were dropped by the recorder (its writer was behind): \
             the stage's state cannot be replayed; record again with a larger --queue-bytes",
            rec.path().display(),
            t.key()
        );
    }
    Ok(())
}

/// The configuration a recording ran with: `override_path` if given, else the recorded
/// file (which must still hold the recorded text), else the recorded text itself.
pub fn recorded_config(
    rec: &Recording,
    override_path: Option<&std::path::Path>,
) -> anyhow::Result<Config> {
    if let Some(p) = override_path {
        return Ok(Config::from_file(p)?);
    }
    let (toml, path) = rec.config()?;
    match path {
        Some(p) if p.exists() => {
            let now = std::fs::read_to_string(&p)?;
            anyhow::ensure!(
                now == toml,
                "the configuration {} changed since the recording; pass --config with the \
                 recorded one (or the new one, to replay against it)",
                p.display()
            );
            Ok(Config::from_file(&p)?)
        }
        _ => Ok(Config::from_toml_str(&toml, "the recorded configuration")?),
    }
}

/// Replays `stage` over `rec` with `cfg` (its weights included).
pub fn replay(
    rec: &Recording,
    cfg: &Config,
    stage: ReplayStage,
    tolerance: Tolerance,
) -> anyhow::Result<ReplayReport> {
    check_recording(rec, stage)?;
    let msgs = rec.messages()?;
    match stage {
        ReplayStage::DrivePath => replay_drive_path(&msgs, cfg, tolerance),
        ReplayStage::Longitudinal => replay_longitudinal(&msgs, cfg, tolerance),
        ReplayStage::Control => replay_control(&msgs, cfg, tolerance),
    }
}

/// Payloads of one topic by frame id, the newest `keep` frames.
struct Recent {
    by_frame: BTreeMap<u64, (FrameHeader, Vec<f32>)>,
    keep: usize,
}

impl Recent {
    fn new(keep: usize) -> Self {
        Self {
            by_frame: BTreeMap::new(),
            keep,
        }
    }

    fn insert(&mut self, m: &RecordedMessage<'_>) {
        self.by_frame
            .insert(m.header.frame_id, (m.header, m.words()));
        while self.by_frame.len() > self.keep {
            self.by_frame.pop_first();
        }
    }

    fn get(&self, topic: Topic, frame: u64) -> anyhow::Result<&(FrameHeader, Vec<f32>)> {
        self.by_frame.get(&frame).ok_or_else(|| {
            anyhow::anyhow!(
                "frame {frame}: the recording holds the stage's output but not its {} input",
                topic.key()
            )
        })
    }
}

fn check_layout(l: &TensorLayout, h: &FrameHeader, words: usize, what: &str) -> anyhow::Result<()> {
    l.check(h, words).map_err(|e| {
        anyhow::anyhow!("{what}: the recorded layout differs from the configuration's ({e}); replay with the recorded configuration")
    })
}

/// Runs one frame of a tensor stage and adds its output to the comparison.
#[allow(clippy::too_many_arguments)]
fn step_tensor_stage<S: aligndrive_runtime::Stage>(
    st: &mut S,
    ctx: &FrameContext,
    inputs: &[&[f32]],
    layouts: &[&TensorLayout],
    out: &mut [f32],
    out_layout: &TensorLayout,
    recorded: &RecordedMessage<'_>,
    cmp: &mut Comparison,
    stage_error: &mut usize,
) {
    let r = st.process(ctx, inputs, layouts, out, out_layout);
    let recorded_error = recorded.header.validity & Validity::STAGE_ERROR != 0;
    if r.is_err() != recorded_error {
        *stage_error += 1;
        cmp.events.push((
            ctx.frame_id,
            match r {
                Err(e) => format!("the stage failed here, not in the run: {e}"),
                Ok(()) => "the stage failed in the run, not here".to_string(),
            },
        ));
    }
    cmp.add_payload(out_layout, ctx.frame_id, &recorded.words(), out);
}

fn finish(cmp: Comparison, stage_error: usize, not_computed: u64) -> anyhow::Result<ReplayReport> {
    anyhow::ensure!(
        cmp.frames > 0,
        "the recording holds no computed output of the stage"
    );
    if stage_error > 0 {
        tracing::warn!(
            frames = stage_error,
            "the stage failed where the run did not, or the reverse"
        );
    }
    Ok(ReplayReport {
        comparison: cmp,
        not_computed,
        idle: 0,
    })
}

fn replay_drive_path(
    msgs: &[RecordedMessage<'_>],
    cfg: &Config,
    tolerance: Tolerance,
) -> anyhow::Result<ReplayReport> {
    let src = crate::weights::open(cfg)?;
    let mut st = DrivePathStage::new(cfg, &src.root())?;
    crate::weights::finish_stage(&src)?;
    let (fl, pl) = (TensorLayout::features(cfg)?, TensorLayout::paths(cfg)?);
    let mut out = vec![0.0f32; pl.len()];
    st.warm_up(&mut out, &pl)?;
    let mut features = Recent::new(16);
    let mut cmp = Comparison::for_layout(&pl, tolerance);
    let (mut not_computed, mut stage_error) = (0, 0);
    for m in msgs {
        match m.topic {
            Topic::Features => features.insert(m),
            Topic::Paths if m.header.validity & Validity::NOT_COMPUTED != 0 => not_computed += 1,
            Topic::Paths => {
                let (fh, fx) = features.get(Topic::Features, m.header.frame_id)?;
                check_layout(&fl, fh, fx.len(), "features")?;
                check_layout(&pl, &m.header, m.payload.len() / 4, "paths")?;
                let ctx = context(fh, &m.header)?;
                step_tensor_stage(
                    &mut st,
                    &ctx,
                    &[fx],
                    &[&fl],
                    &mut out,
                    &pl,
                    m,
                    &mut cmp,
                    &mut stage_error,
                );
            }
            _ => {}
        }
    }
    finish(cmp, stage_error, not_computed)
}

fn replay_longitudinal(
    msgs: &[RecordedMessage<'_>],
    cfg: &Config,
    tolerance: Tolerance,
) -> anyhow::Result<ReplayReport> {
    let src = crate::weights::open(cfg)?;
    let mut st = LongitudinalStage::new(cfg, &src.root(), None)?;
    crate::weights::finish_stage(&src)?;
    let (fl, pl, ol) = (
        TensorLayout::features(cfg)?,
        TensorLayout::paths(cfg)?,
        TensorLayout::plan(cfg)?,
    );
    let mut out = vec![0.0f32; ol.len()];
    st.warm_up(&mut out, &ol)?;
    let (mut features, mut paths) = (Recent::new(16), Recent::new(16));
    let mut cmp = Comparison::for_layout(&ol, tolerance);
    let (mut not_computed, mut stage_error) = (0, 0);
    for m in msgs {
        match m.topic {
            Topic::Features => features.insert(m),
            Topic::Paths => paths.insert(m),
            Topic::Plan if m.header.validity & Validity::NOT_COMPUTED != 0 => not_computed += 1,
            Topic::Plan => {
                let f = m.header.frame_id;
                let (ph, px) = paths.get(Topic::Paths, f)?;
                let (fh, fx) = features.get(Topic::Features, f)?;
                check_layout(&pl, ph, px.len(), "paths")?;
                check_layout(&fl, fh, fx.len(), "features")?;
                check_layout(&ol, &m.header, m.payload.len() / 4, "plan")?;
                let ctx = context(ph, &m.header)?;
                step_tensor_stage(
                    &mut st,
                    &ctx,
                    &[px, fx],
                    &[&pl, &fl],
                    &mut out,
                    &ol,
                    m,
                    &mut cmp,
                    &mut stage_error,
                );
            }
            _ => {}
        }
    }
    finish(cmp, stage_error, not_computed)
}

/// The command fields control replay compares (`law_step` exactly).
const COMMAND_FIELDS: [&str; 6] = [
    "steer",
    "throttle",
    "brake",
    "accel",
    "target_speed",
    "law_step",
];

fn replay_control(
    msgs: &[RecordedMessage<'_>],
    cfg: &Config,
    tolerance: Tolerance,
) -> anyhow::Result<ReplayReport> {
    let mut law = crate::OfficialController::new(&cfg.control)?;
    let ol = TensorLayout::plan(cfg)?;
    let veh = &cfg.runtime.vehicle;
    let mut plans: HashMap<u64, (FrameHeader, Vec<f32>)> = HashMap::new();
    let tl = ol.get(plan_names::WAYPOINTS)?.len;
    let (mut traj, mut fastest) = (vec![0.0f32; tl], vec![0.0f32; tl]);
    let mut cmp = Comparison::new(COMMAND_FIELDS, tolerance);
    let mut idle = 0;
    for m in msgs {
        match m.topic {
            Topic::Plan => {
                // Control keeps the last valid plan; older ones are never stepped on again.
                plans.retain(|f, _| *f + 16 > m.header.frame_id);
                plans.insert(m.header.frame_id, (m.header, m.words()));
            }
            Topic::Command => {
                let Some(c) = m.fixed::<ControlCommand>() else {
                    anyhow::bail!(
                        "a recorded command holds {} bytes, this build's ControlCommand {}: \
                         replay with the build that recorded it",
                        m.payload.len(),
                        size_of::<ControlCommand>()
                    );
                };
                if c.law_step == ControlCommand::LAW_IDLE {
                    idle += 1;
                    continue;
                }
                let Some((ph, px)) = plans.get(&c.law_plan_frame_id) else {
                    anyhow::bail!(
                        "the controller stepped on plan {} but the recording does not hold it",
                        c.law_plan_frame_id
                    );
                };
                check_layout(&ol, ph, px.len(), "plan")?;
                let t = |name| ol.tensor(px, name);
                let state = VehicleState {
                    x: c.vehicle[0],
                    y: c.vehicle[1],
                    yaw: c.vehicle[2],
                    speed: c.vehicle[3],
                    ..VehicleState::default()
                };
                aligndrive_runtime::nodes::reframe(
                    t(plan_names::WAYPOINTS)?,
                    ph.ego,
                    &state,
                    &mut traj,
                );
                aligndrive_runtime::nodes::reframe(
                    t(plan_names::FASTEST_WAYPOINTS)?,
                    ph.ego,
                    &state,
                    &mut fastest,
                );
                let view = PlanView {
                    waypoints: &traj,
                    fastest_waypoints: &fastest,
                    command: t(plan_names::NAV_COMMAND)?[0] as u8,
                    light_state: t(plan_names::LIGHT_STATE)?[0] as u8,
                };
                let frame = c.law_plan_frame_id;
                match law.step(&view, state.speed) {
                    Ok(out) => {
                        let mut r = command_from(out, veh);
                        sanitize(&mut r, veh, cfg.runtime.safe_stop.emergency_decel);
                        let pairs = [
                            (c.steer, r.steer),
                            (c.throttle, r.throttle),
                            (c.brake, r.brake),
                            (c.accel, r.accel),
                            (c.target_speed, r.target_speed),
                            (c.law_step as f32, ControlCommand::LAW_STEPPED as f32),
                        ];
                        for (k, (a, b)) in pairs.into_iter().enumerate() {
                            cmp.add(k, frame, a, b);
                        }
                    }
                    Err(_) => cmp.add(
                        5,
                        frame,
                        c.law_step as f32,
                        ControlCommand::LAW_REFUSED as f32,
                    ),
                }
                cmp.frames += 1;
            }
            _ => {}
        }
    }
    anyhow::ensure!(
        cmp.frames > 0,
        "the recording holds no command on which the controller stepped"
    );
    Ok(ReplayReport {
        comparison: cmp,
        not_computed: 0,
        idle,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use aligndrive_contracts::Stage;

    #[test]
    fn the_context_takes_learn_from_the_recorded_output_header() {
        let mut trigger = FrameHeader::new(Stage::Perception, 4, 1_000);
        trigger.ego = [1.0, 2.0, 0.5, 3.0];
        let mut out = FrameHeader::new(Stage::DrivePath, 4, 1_000);
        // An output marked invalid by its own budget was still learnt from: the header says so.
        out.validity = Validity::LATE;
        out.learn = 1;
        let c = context(&trigger, &out).unwrap();
        assert_eq!(
            (c.frame_id, c.sensor_time_ns, c.ego),
            (4, 1_000, trigger.ego)
        );
        assert!(c.learn);
        out.learn = 0;
        out.validity = 0;
        assert!(!context(&trigger, &out).unwrap().learn);
        out.learn = 2;
        let e = context(&trigger, &out).unwrap_err().to_string();
        assert!(e.contains("learn = 2"), "{e}");
        out.learn = 1;
        trigger.schema_version -= 1;
        let e = context(&trigger, &out).unwrap_err().to_string();
        assert!(e.contains("schema"), "{e}");
    }
}
