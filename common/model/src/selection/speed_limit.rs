//! Speed-limiting of the candidates from the ego speed (official `refine_trajs` in
//! `score_module/compute_b2d_score_wyh.py`): the step speeds of a candidate may change by at
//! most `+max_accel·dt` / `−max_brake·dt` per step, starting from the ego speed at the prefixed
//! zero step; each step is rescaled by limited/ideal speed (unchanged when its ideal speed is
//! ≤ 1e-4 m/s). A standing step (ideal speed 0) is kept at 0 but still lowers the limited
//! speed by at most the brake step, so the next moving step is stretched to that speed: a
//! stop-and-go candidate from speed is scored as faster than it is (official behaviour).

/// Limits `steps` (`[T, 2]` per-step, the zero step first) in place of `out`.
pub fn limit_steps(
    steps: &[f32],
    ego_speed: f32,
    max_accel: f32,
    max_brake: f32,
    dt: f32,
    out: &mut [f32],
) {
    let t_len = steps.len() / 2;
    let up = (f64::from(max_accel) * f64::from(dt)) as f32;
    let down = (-f64::from(max_brake) * f64::from(dt)) as f32;
    let mut v_prev = ego_speed;
    for t in 0..t_len {
        let (dx, dy) = (steps[2 * t], steps[2 * t + 1]);
        let ideal = (dx * dx + dy * dy).sqrt() / dt;
        let v = if t == 0 {
            ego_speed
        } else {
            v_prev + (ideal - v_prev).clamp(down, up)
        };
        let scale = if ideal > 1e-4 { v / ideal } else { 1.0 };
        out[2 * t] = dx * scale;
        out[2 * t + 1] = dy * scale;
        v_prev = v;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fast_candidate_from_standstill_is_slowed_to_the_acceleration_limit() {
        // 0, then 2 m per 0.2 s (10 m/s) steps from 0 m/s: 0.75 m/s gained per step.
        let steps = [0.0, 0.0, 0.0, 2.0, 0.0, 2.0];
        let mut out = [0.0; 6];
        limit_steps(&steps, 0.0, 3.75, 9.0, 0.2, &mut out);
        assert!((out[3] - 0.75 * 0.2).abs() < 1e-6, "{out:?}");
        assert!((out[5] - 1.5 * 0.2).abs() < 1e-6, "{out:?}");
    }

    #[test]
    fn a_stop_from_speed_is_limited_by_the_brake_and_a_standing_step_stretches_the_next() {
        // 10 m/s, then a 0.2 m step (1 m/s ideal): at most 1.8 m/s lost per step.
        let steps = [0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.02];
        let mut out = [0.0; 8];
        limit_steps(&steps, 10.0, 3.75, 9.0, 0.2, &mut out);
        // step 1: v 8.2 → 8.2/1 × 0.2 m; step 2 standing: v 6.4, the step stays 0;
        // step 3: ideal 0.1 m/s, v 4.6 → × 46.
        assert!((out[3] - 1.64).abs() < 1e-5, "{out:?}");
        assert_eq!(out[5], 0.0);
        assert!((out[7] - 0.92).abs() < 1e-5, "{out:?}");
    }
}
