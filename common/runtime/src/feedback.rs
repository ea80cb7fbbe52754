//! The vehicle-state input of control and of the sensor (the ego feedback), monitored like the
//! plan: arrival deadline, data age, the producer's validity, schema, finiteness and range.
//!
//! A rejected state is never used (the last accepted one stays) and never refreshes the
//! input's liveness, so a vehicle that publishes garbage is as late as a silent one. What a
//! fault here leads to is stated where the input is consumed: control enters the minimal-risk
//! manoeuvre at its next step ([`crate::safe_stop`]), the sensor marks its frames invalid.

use aligndrive_config::runtime::VehicleConfig;
use aligndrive_contracts::messages::VehicleState;
use aligndrive_contracts::{FrameHeader, PipelineId, Stage, TopicQos, Validity};

use crate::monitor::{InputMonitor, REJECT_BITS};

/// Slack on the vehicle's own limits before a state counts as out of range (rounding of the
/// integration, not a tolerance for a faulty vehicle).
const RANGE_SLACK: f32 = 1.05;

/// Largest plausible world coordinate (m).
const MAX_WORLD_M: f32 = 1.0e6;

/// Why `s` cannot be used: [`Validity::NON_FINITE`] or [`Validity::OUT_OF_RANGE`] (speed
/// outside `[0, max_speed]`, heading outside (−π, π], steering beyond the road-wheel limit,
/// acceleration beyond the brake or the drive limit, a position beyond 1000 km), or `None`.
pub fn state_problem(s: &VehicleState, v: &VehicleConfig) -> Option<u32> {
    let f = [s.x, s.y, s.yaw, s.speed, s.accel, s.steer_angle, s.yaw_rate];
    if !f.iter().all(|x| x.is_finite()) || !s.odometer.is_finite() {
        return Some(Validity::NON_FINITE);
    }
    let ok = (0.0..=v.max_speed * RANGE_SLACK).contains(&s.speed)
        && s.yaw.abs() <= std::f32::consts::PI * RANGE_SLACK
        && s.steer_angle.abs() <= v.max_steer_angle * RANGE_SLACK
        && (-v.max_brake * RANGE_SLACK..=v.max_accel * RANGE_SLACK).contains(&s.accel)
        && s.x.abs() < MAX_WORLD_M
        && s.y.abs() < MAX_WORLD_M
        && s.odometer >= 0.0;
    (!ok).then_some(Validity::OUT_OF_RANGE)
}

/// One consumer's vehicle-state input: its monitor and the last accepted state.
#[derive(Debug, Clone)]
pub struct StateInput {
    monitor: InputMonitor,
    vehicle: VehicleConfig,
    state: Option<VehicleState>,
}

impl StateInput {
    /// An input published by the vehicle at `vehicle_hz` with the topic's QoS (its deadline
    /// and maximum age are `[runtime.stages.vehicle]`), in a consumer of pipeline `identity`.
    pub fn new(
        vehicle: &VehicleConfig,
        vehicle_hz: f32,
        qos: &TopicQos,
        identity: PipelineId,
    ) -> Self {
        Self {
            monitor: InputMonitor::new(Stage::Vehicle, vehicle_hz, qos, identity),
            vehicle: vehicle.clone(),
            state: None,
        }
    }

    /// Takes one received sample: `Ok` when accepted (it becomes [`StateInput::state`]),
    /// `Err(bits)` with the reasons it was rejected (counted on the monitor). Exact re-sends
    /// (a duplicate, a frozen vehicle) are rejected as `REPEATED_FRAME`.
    pub fn on_sample(&mut self, now_ns: u64, h: &FrameHeader, s: &VehicleState) -> Result<(), u32> {
        if self.monitor.is_resend(now_ns, h) {
            return Err(Validity::REPEATED_FRAME);
        }
        let v = self.monitor.on_arrival(now_ns, h);
        let own = v.0 & REJECT_BITS;
        if own != 0 {
            return Err(own);
        }
        if let Some(bits) = state_problem(s, &self.vehicle) {
            self.monitor.flag_last(bits);
            return Err(bits);
        }
        self.state = Some(*s);
        Ok(())
    }

    /// The validity of the feedback as of now: valid only when the newest state was accepted
    /// and came within the deadline and maximum age.
    pub fn status(&self, now_ns: u64) -> Validity {
        self.monitor.status(now_ns)
    }

    /// The last accepted state (`None` before the first).
    pub fn state(&self) -> Option<&VehicleState> {
        self.state.as_ref()
    }

    /// The monitor (deadline misses, producer liveness, health row).
    pub fn monitor(&self) -> &InputMonitor {
        &self.monitor
    }

    /// The monitor, to record deadline misses and producer events.
    pub fn monitor_mut(&mut self) -> &mut InputMonitor {
        &mut self.monitor
    }
}

#[cfg(test)]
mod tests {
    use aligndrive_testkit::qos::monitor_qos;

    use super::*;

    const MS: u64 = 1_000_000;

    fn input() -> StateInput {
        StateInput::new(
            &VehicleConfig::default(),
            50.0,
            &monitor_qos(100, 100),
            PipelineId::default(),
        )
    }

    fn header(t: u64) -> FrameHeader {
        let mut h = FrameHeader::new(Stage::Vehicle, 0, t);
        h.publish_time_ns = t;
        h
    }

    fn state(speed: f32) -> VehicleState {
        VehicleState {
            speed,
            x: 3.0,
            ..VehicleState::default()
        }
    }

    /// One kind of bad input after a good state: rejected with `bits`, the good state kept,
    /// the feedback invalid at once, and a good state afterwards makes it valid again.
    fn rejects(h: FrameHeader, s: VehicleState, bits: u32) {
        let mut i = input();
        assert_eq!(
            i.on_sample(1000 * MS, &header(1000 * MS), &state(4.0)),
            Ok(())
        );
        assert!(i.status(1010 * MS).is_valid());
        let t = h.publish_time_ns;
        let e = i.on_sample(t, &h, &s).unwrap_err();
        assert!(e & bits != 0, "{}", Validity(e).describe());
        assert_eq!(
            i.state().map(|s| s.speed),
            Some(4.0),
            "a rejected state was used"
        );
        assert!(i.status(t).has(bits), "{}", i.status(t).describe());
        assert_eq!(i.monitor().rejected(), 1);
        let t2 = t + 20 * MS;
        assert_eq!(i.on_sample(t2, &header(t2), &state(5.0)), Ok(()));
        assert!(i.status(t2).is_valid());
    }

    #[test]
    fn a_non_finite_state_is_rejected() {
        let s = VehicleState {
            yaw: f32::NAN,
            ..state(4.0)
        };
        rejects(header(1020 * MS), s, Validity::NON_FINITE);
    }

    #[test]
    fn an_out_of_range_state_is_rejected() {
        for s in [
            state(-1.0),
            state(1000.0),
            VehicleState {
                accel: 50.0,
                ..state(4.0)
            },
            VehicleState {
                steer_angle: 3.0,
                ..state(4.0)
            },
            VehicleState {
                x: 1.0e7,
                ..state(4.0)
            },
        ] {
            rejects(header(1020 * MS), s, Validity::OUT_OF_RANGE);
        }
    }

    #[test]
    fn a_future_stamp_is_rejected() {
        let mut h = header(5000 * MS);
        h.publish_time_ns = 1020 * MS;
        rejects(h, state(4.0), Validity::FUTURE_STAMP);
    }

    #[test]
    fn a_wrong_schema_is_rejected() {
        let mut h = header(1020 * MS);
        h.schema_version += 1;
        rejects(h, state(4.0), Validity::SCHEMA_MISMATCH);
    }

    #[test]
    fn a_stale_or_repeated_state_is_rejected() {
        // Stamped 300 ms ago (a frozen vehicle's old sample with a new publish time).
        let mut h = header(720 * MS);
        h.publish_time_ns = 1020 * MS;
        rejects(h, state(4.0), Validity::STALE);
        // The same sample sent twice.
        let mut i = input();
        let h = header(1000 * MS);
        assert_eq!(i.on_sample(1000 * MS, &h, &state(4.0)), Ok(()));
        assert_eq!(
            i.on_sample(1005 * MS, &h, &state(4.0)),
            Err(Validity::REPEATED_FRAME)
        );
    }

    #[test]
    fn silence_and_garbage_make_the_feedback_late() {
        let mut i = input();
        assert!(i.status(0).has(Validity::MISSING_INPUT));
        assert_eq!(
            i.on_sample(1000 * MS, &header(1000 * MS), &state(4.0)),
            Ok(())
        );
        // Silence: late one deadline (100 ms) after the last accepted state.
        assert!(i.status(1100 * MS).is_valid());
        assert!(i.status(1101 * MS).has(Validity::LATE));
        // Garbage every 20 ms is no better than silence.
        let mut i = input();
        assert_eq!(
            i.on_sample(1000 * MS, &header(1000 * MS), &state(4.0)),
            Ok(())
        );
        for k in 1..=10u64 {
            let t = (1000 + 20 * k) * MS;
            let bad = VehicleState {
                speed: f32::INFINITY,
                ..state(4.0)
            };
            assert!(i.on_sample(t, &header(t), &bad).is_err());
        }
        assert!(
            i.status(1200 * MS)
                .has(Validity::LATE | Validity::NON_FINITE)
        );
        assert!(!i.monitor().alive(1200 * MS));
    }
}
