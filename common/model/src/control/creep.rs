//! The agent's stuck detection and creep (forced move) state machine
//! (`official:leaderboard/team_code/aligndrive_b2d_agent.py AlignDriveAgent.run_step`, the
//! "creep" block): a counter grows by one per frame below `stuck_speed` and shrinks by one
//! (not below 0) otherwise; above `stuck_frames` (`stuck_frames_light` when the seen light is
//! red or yellow, states 1 and 2) a creep of `creep_frames` (`creep_frames_light` at red or
//! yellow) frames starts. During the creep the controller follows the fastest passing
//! candidate with the stuck speed range, and the next frame's selection runs with soft scores
//! and without the red-light boost. When the creep ends the counter restarts from 0.

use aligndrive_config::ControlConfig;

/// The state machine's memory.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct CreepState {
    /// Frames counted as stuck (`stuck_detector`).
    pub stuck_counter: u32,
    /// Frame of the creep in progress, 0 when none (`forced_move`).
    pub creep_frame: u32,
}

impl CreepState {
    /// Advances one frame; returns whether this frame creeps (`command_log == 'man'`).
    pub fn update(&mut self, cfg: &ControlConfig, speed: f64, light_state: u8) -> bool {
        let red_or_yellow = matches!(light_state, 1 | 2);
        let limit = if red_or_yellow {
            cfg.stuck_frames_light
        } else {
            cfg.stuck_frames
        };
        let creep_len = if red_or_yellow {
            cfg.creep_frames_light
        } else {
            cfg.creep_frames
        };
        if speed < cfg.stuck_speed {
            self.stuck_counter += 1;
        } else {
            self.stuck_counter = self.stuck_counter.saturating_sub(1);
        }
        if self.creep_frame > 0 {
            if self.creep_frame < creep_len {
                self.creep_frame += 1;
                true
            } else {
                self.stuck_counter = 0;
                self.creep_frame = 0;
                false
            }
        } else if self.stuck_counter > limit {
            self.creep_frame = 1;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn creep_starts_after_the_limit_lasts_its_frames_then_restarts_counting() {
        let cfg = ControlConfig {
            stuck_frames: 3,
            creep_frames: 2,
            ..ControlConfig::default()
        };
        let mut s = CreepState::default();
        let seq: Vec<bool> = (0..10).map(|_| s.update(&cfg, 0.0, 0)).collect();
        // counter 1,2,3 → no; 4 > 3 → creep frame 1; frame 2; end (reset); 1,2,3; 4 → creep.
        assert_eq!(
            seq,
            [
                false, false, false, true, true, false, false, false, false, true
            ]
        );
    }

    #[test]
    fn moving_shrinks_the_counter_and_a_red_light_waits_longer() {
        let cfg = ControlConfig {
            stuck_frames: 2,
            stuck_frames_light: 4,
            ..ControlConfig::default()
        };
        let mut s = CreepState::default();
        s.update(&cfg, 0.0, 1);
        s.update(&cfg, 0.0, 1);
        s.update(&cfg, 5.0, 1);
        assert_eq!(s.stuck_counter, 1);
        for _ in 0..3 {
            assert!(!s.update(&cfg, 0.0, 1));
        }
        assert!(s.update(&cfg, 0.0, 1), "counter 5 > 4 at red");
        let mut g = CreepState::default();
        let starts = (0..3).map(|_| g.update(&cfg, 0.0, 3)).collect::<Vec<_>>();
        assert_eq!(starts, [false, false, true], "green uses the normal limit");
    }
}
