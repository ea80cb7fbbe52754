//! Hand-made trajectories for each controller rule and both behaviours of the two defects.

use super::*;

/// Absolute waypoints of a constant-speed straight run at `v` m/s (5 Hz), 15 steps.
fn straight(v: f32) -> Vec<f32> {
    (1..=15).flat_map(|t| [0.0, v * 0.2 * t as f32]).collect()
}

fn inputs<'a>(w: &'a [f32], fastest: &'a [f32], speed: f32, command: u8) -> ControlInputs<'a> {
    ControlInputs {
        waypoints: w,
        fastest_waypoints: fastest,
        speed,
        command,
        light_state: 0,
    }
}

#[test]
fn accelerates_towards_the_desired_speed_without_steering() {
    let w = straight(5.0);
    let mut c = Controller::new(&ControlConfig::default()).unwrap();
    let o = c.step(&inputs(&w, &w, 0.0, 3)).unwrap();
    assert!((o.desired_speed - 5.0).abs() < 1e-5);
    assert_eq!(o.angle, 0.0);
    assert_eq!(o.steer, 0.0);
    // 5·5 + 0.2·(5/40) + 1·5 → clipped to 8, the vehicle gets 1.
    assert_eq!(o.throttle_pid, 8.0);
    assert_eq!((o.throttle, o.brake), (1.0, 0.0));
}

#[test]
fn brakes_for_a_stop_an_overspeed_and_at_the_ceiling() {
    let mut c = Controller::new(&ControlConfig::default()).unwrap();
    let stop = vec![0.0; 30];
    let o = c.step(&inputs(&stop, &stop, 3.0, 3)).unwrap();
    assert_eq!((o.throttle, o.brake), (0.0, 1.0));
    let w = straight(5.0);
    let o = c.step(&inputs(&w, &w, 5.6, 3)).unwrap();
    assert_eq!((o.throttle, o.brake), (0.0, 1.0), "5.6 / 5 > 1.1");
    let o = c.step(&inputs(&w, &w, 5.4, 3)).unwrap();
    assert_eq!(o.brake, 0.0);
    let fast = straight(20.0);
    let o = c.step(&inputs(&fast, &fast, 10.0, 3)).unwrap();
    assert_eq!(o.desired_speed, 10.0, "clamped to max_desired_speed");
    assert_eq!(o.brake, 1.0, "speed at the ceiling always brakes");
}

#[test]
fn steers_at_waypoint_0_with_gains_per_command_and_at_waypoint_4_for_a_lane_change() {
    let mut w = straight(5.0);
    w[0] = 1.0; // waypoint 0 at (1, 1): 45° right → angle 0.5
    let mut c = Controller::new(&ControlConfig::default()).unwrap();
    let o = c.step(&inputs(&w, &w, 5.0, 3)).unwrap();
    assert!((o.angle - 0.5).abs() < 1e-6);
    assert!((o.steer - 1.0).abs() < 1e-6, "3.0·0.5 clipped to 1");
    let mut r = Controller::new(&ControlConfig::default()).unwrap();
    let o = r.step(&inputs(&w, &w, 5.0, 1)).unwrap();
    // RIGHT: 1.8·0.5 + 0.2·(0.5/40)
    assert!(
        (f64::from(o.steer) - (0.9 + 0.2 * 0.5 / 40.0)).abs() < 1e-6,
        "{}",
        o.steer
    );
    let mut l = Controller::new(&ControlConfig::default()).unwrap();
    let o = l.step(&inputs(&w, &w, 5.0, 4)).unwrap();
    assert_eq!(
        o.angle, 0.0,
        "CHANGE_LANE_LEFT aims at waypoint 4 (straight ahead)"
    );
    // a point behind or at the origin gives no steering.
    let mut b = straight(5.0);
    b[0] = 1.0;
    b[1] = -0.5;
    assert_eq!(l.step(&inputs(&b, &b, 5.0, 3)).unwrap().angle, 0.0);
}

/// Angles +, −, +, − with the RIGHT gains (KI 0.2): the steer after the third sign change.
fn steer_after_resets(bugs: bool) -> Vec<f32> {
    let cfg = ControlConfig {
        official_state_bugs: bugs,
        ..ControlConfig::default()
    };
    let mut c = Controller::new(&cfg).unwrap();
    let mut out = Vec::new();
    for x in [1.0, -1.0, 1.0, -1.0] {
        let mut w = straight(5.0);
        w[0] = x * 0.2;
        let o = c.step(&inputs(&w, &w, 5.0, 1)).unwrap();
        assert!(o.window_reset || out.is_empty());
        out.push(o.steer);
    }
    out
}

#[test]
fn turn_window_reset_official_clears_once_fixed_clears_every_time() {
    let official = steer_after_resets(true);
    let fixed = steer_after_resets(false);
    // the first reset clears in both: frames 0 and 1 agree.
    assert_eq!(official[..2], fixed[..2]);
    // then the official window keeps the errors of the frames since the first reset.
    assert_ne!(official[2], fixed[2]);
    let a = (std::f64::consts::FRAC_PI_2 - 1.0f64.atan2(0.2)).to_degrees() / 90.0;
    // fixed: the window holds only the current error: 1.8·a + 0.2·a/40.
    let want = 1.8 * a + 0.2 * a / 40.0;
    assert!(
        (f64::from(fixed[2]) - want).abs() < 1e-5,
        "{} {want}",
        fixed[2]
    );
    // official frame 2: window [.., −a, +a] → mean 0.
    assert!(
        (f64::from(official[2]) - 1.8 * a).abs() < 1e-5,
        "{}",
        official[2]
    );
}

/// A creep episode then normal driving; the desired speed of a trajectory whose later steps
/// are faster shows which speed range is in use.
fn ranges_after_creep(bugs: bool) -> Vec<(bool, bool, f64)> {
    let cfg = ControlConfig {
        official_state_bugs: bugs,
        stuck_frames: 2,
        creep_frames: 2,
        ..ControlConfig::default()
    };
    let mut c = Controller::new(&cfg).unwrap();
    // steps 0.2, 0.2, 1, 1, 1, 1 m
    let w: Vec<f32> = [0.2, 0.4, 1.4, 2.4, 3.4, 4.4]
        .iter()
        .chain([5.4f32; 9].iter())
        .flat_map(|&y| [0.0, y])
        .collect();
    let mut out = Vec::new();
    for speed in [0.0, 0.0, 0.0, 0.0, 0.0, 2.0] {
        let o = c.step(&inputs(&w, &w, speed, 3)).unwrap();
        out.push((o.is_stuck, o.stuck_range, o.desired_speed));
    }
    out
}

#[test]
fn stuck_range_official_stays_fixed_returns_after_the_creep() {
    let official = ranges_after_creep(true);
    let fixed = ranges_after_creep(false);
    // counter 1, 2, 3 > 2 → creep frames 3 and 4 (0-based 2, 3), ends at frame 4.
    let creeping: Vec<bool> = official.iter().map(|r| r.0).collect();
    assert_eq!(creeping, [false, false, true, true, false, false]);
    assert_eq!(fixed.iter().map(|r| r.0).collect::<Vec<_>>(), creeping);
    // normal range (0,1),(1,2): (0.2+1.0)/2·5 = 3; stuck range (0..4): (0.2+1+1+1+1)/5·5 = 4.2
    assert!((official[0].2 - 3.0).abs() < 1e-5);
    assert!((official[2].2 - 4.2).abs() < 1e-5);
    assert!(
        official[5].1 && (official[5].2 - 4.2).abs() < 1e-5,
        "{official:?}"
    );
    assert!(!fixed[5].1 && (fixed[5].2 - 3.0).abs() < 1e-5, "{fixed:?}");
}

#[test]
fn creep_follows_the_fastest_passing_candidate() {
    let cfg = ControlConfig {
        stuck_frames: 0,
        ..ControlConfig::default()
    };
    let mut c = Controller::new(&cfg).unwrap();
    let stop = vec![0.0; 30];
    let go = straight(2.0);
    let o = c.step(&inputs(&stop, &go, 0.0, 3)).unwrap();
    assert!(o.is_stuck && o.used_fastest);
    assert!(o.desired_speed > 1.9 && o.throttle > 0.0 && o.brake == 0.0);
}

#[test]
fn bad_inputs_are_refused() {
    let mut c = Controller::new(&ControlConfig::default()).unwrap();
    let w = straight(5.0);
    let mut nan = w.clone();
    nan[3] = f32::NAN;
    assert_eq!(
        c.step(&inputs(&nan, &w, 1.0, 3)),
        Err(ControlError::NonFinite("waypoints"))
    );
    assert!(matches!(
        c.step(&inputs(&w[..8], &w, 1.0, 3)),
        Err(ControlError::Shape { .. })
    ));
    assert!(c.step(&inputs(&w, &w, f32::INFINITY, 3)).is_err());
    assert!(c.step(&inputs(&w, &w, 1.0, 6)).is_err());
}

#[test]
fn an_invalid_config_is_refused_not_indexed() {
    let cfg = ControlConfig {
        aim_waypoint: 9,
        ..ControlConfig::default()
    };
    let e = Controller::new(&cfg).unwrap_err().to_string();
    assert!(e.contains("control.aim_waypoint"), "{e}");
}
