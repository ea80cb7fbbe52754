//! The official PID with its error window (`official:leaderboard/team_code/pid_controller.py
//! PID`): the window starts as `n` zeros and keeps the last `n` errors; the integral term is
//! the window's mean, the derivative the difference of its last two entries.

use std::collections::VecDeque;

/// A PID controller on a fixed-length error window.
#[derive(Debug, Clone)]
pub struct Pid {
    /// Proportional gain.
    pub kp: f64,
    /// Integral gain (on the window mean).
    pub ki: f64,
    /// Derivative gain (on the last difference).
    pub kd: f64,
    window: VecDeque<f64>,
    n: usize,
    official_aliasing: bool,
    aliased: bool,
}

impl Pid {
    /// A controller whose window holds `n ≥ 2` errors, initially zeros. With
    /// `official_aliasing`, [`Pid::reset_window`] behaves as the official code (only the first
    /// reset clears).
    pub fn new(kp: f64, ki: f64, kd: f64, n: usize, official_aliasing: bool) -> Self {
        let n = n.max(2);
        let mut window = VecDeque::with_capacity(n);
        window.extend(std::iter::repeat_n(0.0, n));
        Self {
            kp,
            ki,
            kd,
            window,
            n,
            official_aliasing,
            aliased: false,
        }
    }

    /// Appends `error` and returns `kp·error + ki·mean(window) + kd·(w[-1] − w[-2])`.
    pub fn step(&mut self, error: f64) -> f64 {
        if self.window.len() == self.n {
            self.window.pop_front();
        }
        self.window.push_back(error);
        let mean = self.window.iter().sum::<f64>() / self.window.len() as f64;
        let len = self.window.len();
        let derivative = self.window[len - 1] - self.window[len - 2];
        self.kp * error + self.ki * mean + self.kd * derivative
    }

    /// Clears the window to zeros (the steering reset on a sign change of the angle).
    ///
    /// Official defect (`official_aliasing`): the reset assigns the controller's spare empty
    /// deque to the window by reference, so from then on both names hold one deque and every
    /// later "reset" assigns the window to itself: only the FIRST reset clears. Fixed: every
    /// reset clears.
    pub fn reset_window(&mut self) {
        if self.official_aliasing && self.aliased {
            return;
        }
        self.aliased = true;
        for e in self.window.iter_mut() {
            *e = 0.0;
        }
    }

    /// The errors in the window, oldest first.
    pub fn window(&self) -> impl Iterator<Item = f64> + '_ {
        self.window.iter().copied()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integral_is_the_window_mean_and_derivative_the_last_difference() {
        let mut p = Pid::new(0.0, 1.0, 0.0, 4, true);
        assert_eq!(p.step(4.0), 1.0);
        assert_eq!(p.step(4.0), 2.0);
        let mut d = Pid::new(0.0, 0.0, 1.0, 4, true);
        d.step(1.0);
        assert_eq!(d.step(3.0), 2.0);
        // the window forgets after n steps.
        for _ in 0..4 {
            p.step(0.0);
        }
        assert_eq!(p.step(0.0), 0.0);
    }

    fn after_two_resets(official: bool) -> f64 {
        let mut p = Pid::new(0.0, 1.0, 0.0, 4, official);
        p.step(4.0);
        p.reset_window(); // first reset: clears in both behaviours
        p.step(4.0);
        p.step(4.0);
        p.reset_window(); // second reset: a no-op in the official behaviour
        p.step(0.0)
    }

    #[test]
    fn official_window_reset_clears_only_once() {
        // official: window [0, 4, 4, 0] → mean 2; fixed: [0, 0, 0, 0] → 0.
        assert_eq!(after_two_resets(true), 2.0);
        assert_eq!(after_two_resets(false), 0.0);
    }
}
