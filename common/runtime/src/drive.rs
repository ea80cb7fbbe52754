//! What a run did on the road, as the launcher watches it: one progress line per frame and the
//! drive's summary (distance, mean and maximum speed, time in each safety mode, every
//! minimal-risk manoeuvre with its reason). Plain code over the observed messages.

use std::fmt;

use aligndrive_contracts::Validity;
use aligndrive_contracts::messages::{ControlCommand, ControlMode, VehicleState};

use crate::traffic_light::LightState;

/// Most manoeuvres listed one by one in the summary (the rest are counted).
const MAX_LISTED_MRMS: usize = 32;

/// One frame of the run, for the progress line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameProgress {
    /// Camera frame id.
    pub frame: u64,
    /// Frames the sensor emits (`None`: until stopped).
    pub frames: Option<u64>,
    /// Time since the first frame's capture on the pipeline clock (s; lockstep: simulation).
    pub sim_time_s: f64,
    /// Capture of the frame to control's command about it (ms).
    pub e2e_ms: f64,
    /// The selected drive path and longitudinal candidate (`None`: not in the plan).
    pub selection: Option<(u32, u32)>,
    /// Control's command about this frame.
    pub command: ControlCommand,
    /// The vehicle's speed (m/s) and distance driven (m) when the command went out.
    pub speed: f32,
    /// Distance driven since the start (m).
    pub distance_m: f64,
    /// The traffic light of this frame's plan: the scene's ground truth and the state the
    /// longitudinal head perceived (`None`: not in the plan).
    pub light: Option<FrameLight>,
}

/// The traffic light of one frame: ground truth (`scene.light`) beside perception
/// (`long.light_state`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameLight {
    /// The scene's nearest light ahead.
    pub truth: LightState,
    /// Its distance ahead (m).
    pub distance_m: f32,
    /// What the longitudinal head found among the perceived agents.
    pub perceived: LightState,
}

impl fmt::Display for FrameLight {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.truth == LightState::None {
            write!(f, "light none/{}", self.perceived.name())
        } else {
            write!(
                f,
                "light {} {:.0} m/{}",
                self.truth.name(),
                self.distance_m,
                self.perceived.name()
            )
        }
    }
}

impl fmt::Display for FrameProgress {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let of = self.frames.map_or_else(|| "-".into(), |n| n.to_string());
        let sel = self
            .selection
            .map_or_else(|| "-/-".into(), |(p, c)| format!("{p}/{c}"));
        let c = &self.command;
        let light = self
            .light
            .map_or_else(|| "light -".into(), |l| l.to_string());
        write!(
            f,
            "frame {:>5}/{of}  t {:>7.2} s  e2e {:>8.1} ms  path/cand {sel:>5}  {:<14} \
             steer {:+.2} thr {:.2} brk {:.2} acc {:+.2}  v {:>5.2} m/s  d {:>7.1} m  {light}",
            self.frame,
            self.sim_time_s,
            self.e2e_ms,
            c.mode().name(),
            c.steer,
            c.throttle,
            c.brake,
            c.accel,
            self.speed,
            self.distance_m
        )
    }
}

/// One minimal-risk manoeuvre of the run.
#[derive(Debug, Clone, PartialEq)]
pub struct Mrm {
    /// When it started (s since the first command, on the drive's clock).
    pub at_s: f64,
    /// Comfort or emergency stop.
    pub mode: ControlMode,
    /// The reasons control gave.
    pub reason: String,
}

/// The drive of one run.
#[derive(Debug, Clone, Default)]
pub struct DriveLog {
    first_odometer: Option<f64>,
    odometer: f64,
    last_state: Option<(u64, f32)>,
    speed_integral: f64,
    driven_s: f64,
    max_speed: f32,
    first_cmd_ns: Option<u64>,
    mode: Option<(ControlMode, u64)>,
    mode_ns: [u64; 6],
    mrms: Vec<Mrm>,
    mrm_count: usize,
    /// Planned frames per ground-truth light state (none, red, yellow, green).
    light_frames: [u64; 4],
    /// Of those with a light, the frames whose perceived state matched it.
    light_matched: u64,
}

impl DriveLog {
    /// Records a vehicle state observed at `t_ns` (non-finite ones are skipped).
    pub fn on_state(&mut self, t_ns: u64, s: &VehicleState) {
        if !(s.speed.is_finite() && s.odometer.is_finite()) {
            return;
        }
        self.first_odometer.get_or_insert(s.odometer);
        self.odometer = s.odometer;
        if let Some((t0, v0)) = self.last_state {
            let dt = t_ns.saturating_sub(t0) as f64 * 1e-9;
            self.speed_integral += 0.5 * f64::from(v0 + s.speed) * dt;
            self.driven_s += dt;
        }
        self.last_state = Some((t_ns, s.speed));
        self.max_speed = self.max_speed.max(s.speed);
    }

    /// Records a command at `t_ns` on the drive's clock (the wall clock, or the simulation
    /// time under lockstep): the time in each mode, and a manoeuvre when
    /// control enters a comfort or emergency stop from any other mode but the other stop.
    pub fn on_command(&mut self, t_ns: u64, c: &ControlCommand) {
        let t0 = *self.first_cmd_ns.get_or_insert(t_ns);
        let mode = c.mode();
        let stop =
            |m: ControlMode| matches!(m, ControlMode::ComfortStop | ControlMode::EmergencyStop);
        if let Some((prev, since)) = self.mode {
            self.mode_ns[prev as usize] += t_ns.saturating_sub(since);
            if stop(mode) && !stop(prev) && prev != ControlMode::Standstill {
                self.push_mrm(t_ns, t0, mode, c.reason);
            }
        } else if stop(mode) {
            self.push_mrm(t_ns, t0, mode, c.reason);
        }
        self.mode = Some((mode, t_ns));
    }

    fn push_mrm(&mut self, t_ns: u64, t0: u64, mode: ControlMode, reason: u32) {
        self.mrm_count += 1;
        if self.mrms.len() < MAX_LISTED_MRMS {
            self.mrms.push(Mrm {
                at_s: t_ns.saturating_sub(t0) as f64 * 1e-9,
                mode,
                reason: Validity(reason).describe(),
            });
        }
    }

    /// Records the traffic light of one planned frame.
    pub fn on_light(&mut self, l: &FrameLight) {
        self.light_frames[l.truth as usize] += 1;
        if l.truth != LightState::None && l.perceived == l.truth {
            self.light_matched += 1;
        }
    }

    /// Planned frames per ground-truth light state (none, red, yellow, green) and, of those
    /// with a light, how many the head perceived as that state.
    pub fn lights(&self) -> ([u64; 4], u64) {
        (self.light_frames, self.light_matched)
    }

    /// Distance driven (m).
    pub fn distance_m(&self) -> f64 {
        self.first_odometer.map_or(0.0, |o| self.odometer - o)
    }

    /// Time-weighted mean speed (m/s) and maximum speed.
    pub fn speeds(&self) -> (f64, f32) {
        let mean = if self.driven_s > 0.0 {
            self.speed_integral / self.driven_s
        } else {
            0.0
        };
        (mean, self.max_speed)
    }

    /// Seconds spent in `mode` (up to the last command).
    pub fn time_in(&self, mode: ControlMode) -> f64 {
        self.mode_ns[mode as usize] as f64 * 1e-9
    }

    /// The manoeuvres listed (at most 32) and how many there were.
    pub fn mrms(&self) -> (&[Mrm], usize) {
        (&self.mrms, self.mrm_count)
    }
}

impl fmt::Display for DriveLog {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (mean, max) = self.speeds();
        writeln!(
            f,
            "drive: {:.1} m, mean speed {mean:.2} m/s, max {max:.2} m/s",
            self.distance_m()
        )?;
        let modes = [
            ControlMode::Init,
            ControlMode::Nominal,
            ControlMode::Hold,
            ControlMode::ComfortStop,
            ControlMode::EmergencyStop,
            ControlMode::Standstill,
        ];
        let parts: Vec<String> = modes
            .iter()
            .map(|m| format!("{} {:.1} s", m.name(), self.time_in(*m)))
            .collect();
        writeln!(f, "time per safety mode: {}", parts.join(", "))?;
        let ([none, red, yellow, green], matched) = self.lights();
        if none + red + yellow + green > 0 {
            writeln!(
                f,
                "traffic light ahead (scene ground truth, planned frames): red {red}, yellow \
                 {yellow}, green {green}, none {none}; perceived as that state in {matched} of {}",
                red + yellow + green
            )?;
        }
        let (listed, n) = self.mrms();
        writeln!(f, "minimal-risk manoeuvres: {n}")?;
        for m in listed {
            writeln!(
                f,
                "  at {:>7.2} s  {:<14} {}",
                m.at_s,
                m.mode.name(),
                m.reason
            )?;
        }
        if n > listed.len() {
            writeln!(f, "  ... and {} more", n - listed.len())?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    fn cmd(mode: ControlMode, reason: u32) -> ControlCommand {
        ControlCommand {
            mode: mode as u32,
            reason,
            ..ControlCommand::default()
        }
    }

    #[test]
    fn the_drive_is_summed_from_states_and_commands() {
        let mut d = DriveLog::default();
        for (k, v) in [0.0f32, 2.0, 4.0, 4.0].iter().enumerate() {
            let s = VehicleState {
                speed: *v,
                odometer: 10.0 + k as f64 * 3.0,
                ..VehicleState::default()
            };
            d.on_state(k as u64 * S, &s);
        }
        // A NaN state (a corrupt sample) is skipped.
        let bad = VehicleState {
            speed: f32::NAN,
            ..VehicleState::default()
        };
        d.on_state(4 * S, &bad);
        assert_eq!(d.distance_m(), 9.0);
        let (mean, max) = d.speeds();
        assert!((mean - 8.0 / 3.0).abs() < 1e-9, "{mean}");
        assert_eq!(max, 4.0);
        d.on_command(0, &cmd(ControlMode::Nominal, 0));
        d.on_command(2 * S, &cmd(ControlMode::Hold, Validity::LATE));
        d.on_command(3 * S, &cmd(ControlMode::ComfortStop, Validity::LATE));
        d.on_command(
            4 * S,
            &cmd(ControlMode::EmergencyStop, Validity::PRODUCER_DEAD),
        );
        d.on_command(5 * S, &cmd(ControlMode::Standstill, 0));
        d.on_command(6 * S, &cmd(ControlMode::Nominal, 0));
        d.on_command(
            7 * S,
            &cmd(ControlMode::EmergencyStop, Validity::NON_FINITE),
        );
        assert_eq!(d.time_in(ControlMode::Nominal), 3.0);
        assert_eq!(d.time_in(ControlMode::Hold), 1.0);
        let (m, n) = d.mrms();
        // The escalation from comfort to emergency is one manoeuvre.
        assert_eq!(n, 2);
        assert_eq!(
            (m[0].at_s, m[0].mode, m[0].reason.as_str()),
            (3.0, ControlMode::ComfortStop, "late")
        );
        assert_eq!(m[1].reason, "non_finite");
        let light = |truth, perceived| FrameLight {
            truth,
            distance_m: 30.0,
            perceived,
        };
        d.on_light(&light(LightState::Red, LightState::Red));
        d.on_light(&light(LightState::Red, LightState::None));
        d.on_light(&light(LightState::Green, LightState::Red));
        d.on_light(&light(LightState::None, LightState::None));
        assert_eq!(d.lights(), ([1, 2, 0, 1], 1));
        assert_eq!(
            light(LightState::Red, LightState::None).to_string(),
            "light red 30 m/none"
        );
        let text = d.to_string();
        assert!(
            text.contains("drive: 9.0 m") && text.contains("minimal-risk manoeuvres: 2"),
            "{text}"
        );
        assert!(
            text.contains("red 2, yellow 0, green 1, none 1; perceived as that state in 1 of 3"),
            "{text}"
        );
    }
}
