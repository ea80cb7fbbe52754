//! Algorithm 2, Displacement Ground-truth Generation, and our safety refinement.
//!
//! **Paper.** Find the last safe step `t_new` (ego at least d_safe from the inserted agent),
//! take `β = cum[t_new] / cum[T]` (distance travelled to the new terminal point over the
//! original travel) and scale every per-step displacement by β. We read "the last safe
//! timestep" as the last step of the *leading* run of safe steps, i.e. the step before the
//! first unsafe one: taking a safe step that lies after an unsafe one would let the ego drive
//! through the agent.
//!
//! **Beyond the paper.** Uniform scaling changes *when* the ego is where, so a moving agent
//! can still be closer than d_safe at some intermediate step. After scaling we check every
//! step t = 0..=T; if one is unsafe we search the largest safe β in `[0, β_paper]`: a grid of
//! `refine_grid` points from β_paper down to 0, then `refine_iters` bisection steps between
//! the first safe grid point and the unsafe point above it, always keeping the safe end. The
//! returned β is therefore *verified* safe at every step, whether or not safety is monotone
//! in β. If no grid point is safe, not even β = 0 (standing still: the agent drives into the
//! stopped ego), the relabel is [`Relabel::Unsafe`] and the caller rejects the insertion.

use crate::config::AugmentConfig;
use crate::frame::GtFrame;
use crate::geometry::{Plane, Vec2, cumulative};

/// The first step at which `ego` and `agent` centres are closer than `d_safe`.
pub fn first_unsafe_step(ego: &[Vec2], agent: &[Vec2], d_safe: f32) -> Option<usize> {
    ego.iter().zip(agent).position(|(e, a)| e.dist(*a) < d_safe)
}

/// Whether every step keeps at least `d_safe` between the centres.
pub fn is_safe(ego: &[Vec2], agent: &[Vec2], d_safe: f32) -> bool {
    first_unsafe_step(ego, agent, d_safe).is_none()
}

/// The paper's β for a first unsafe step `first_unsafe` (>= 1): `t_new = first_unsafe - 1`,
/// `β = cum[t_new] / cum[T]`. `None` when step 0 is already unsafe (no safe prefix exists).
pub fn paper_beta(disp: &[f32], first_unsafe: usize) -> Option<f32> {
    let t_new = first_unsafe.checked_sub(1)?;
    let cum = cumulative(disp);
    let total = *cum.last()?;
    if total <= 0.0 {
        return Some(0.0);
    }
    Some((cum[t_new.min(disp.len())] / total).clamp(0.0, 1.0))
}

/// Uniform scaling of the per-step displacements: `β · disp`.
pub fn scale_displacements(disp: &[f32], beta: f32) -> Vec<f32> {
    disp.iter().map(|d| d * beta).collect()
}

/// Labels after a relabel that moved the ego.
#[derive(Debug, Clone, PartialEq)]
pub struct Relabelled {
    /// β from Algorithm 2.
    pub beta_paper: f32,
    /// β used (equal to `beta_paper` unless refined).
    pub beta: f32,
    /// Whether the safety refinement had to lower β.
    pub refined: bool,
    /// New per-step displacements `β · disp`.
    pub disp: Vec<f32>,
    /// New positions along the drive path, t = 0..=T.
    pub traj: Vec<Vec2>,
}

/// The result of relabelling one frame against one inserted agent.
#[derive(Debug, Clone, PartialEq)]
pub enum Relabel {
    /// The original trajectory is safe at every step; labels stay as they are.
    Unchanged,
    /// Displacements were scaled; the new trajectory is safe at every step.
    Scaled(Relabelled),
    /// No β in `[0, β_paper]` is safe (`beta_paper` is `None` when step 0 is already unsafe).
    Unsafe {
        /// β from Algorithm 2, if it exists.
        beta_paper: Option<f32>,
    },
}

/// Relabels `frame` against an inserted agent whose centres are `agent` (t = 0..=T).
pub fn relabel(frame: &GtFrame, agent: &[Vec2], cfg: &AugmentConfig) -> Relabel {
    let d_safe = cfg.safe_distance_m;
    let Some(first) = first_unsafe_step(&frame.ego_traj, agent, d_safe) else {
        return Relabel::Unchanged;
    };
    let Some(beta_paper) = paper_beta(&frame.ego_disp, first) else {
        return Relabel::Unsafe { beta_paper: None };
    };
    let candidate = |beta: f32| {
        let disp = scale_displacements(&frame.ego_disp, beta);
        let traj = frame.positions_for(&disp);
        let safe = is_safe(&traj, agent, d_safe);
        (safe, disp, traj)
    };
    let done = |beta: f32, disp, traj| {
        Relabel::Scaled(Relabelled {
            beta_paper,
            beta,
            refined: beta != beta_paper,
            disp,
            traj,
        })
    };
    let (safe, disp, traj) = candidate(beta_paper);
    if safe {
        return done(beta_paper, disp, traj);
    }
    let n = cfg.refine_grid.max(1);
    let mut unsafe_beta = beta_paper;
    for i in 1..=n {
        let b = beta_paper * (1.0 - i as f32 / n as f32);
        let (safe, disp, traj) = candidate(b);
        if !safe {
            unsafe_beta = b;
            continue;
        }
        // Bisect between the safe `b` and the unsafe point above it, keeping the safe end.
        let (mut lo, mut best) = (b, (disp, traj));
        let mut hi = unsafe_beta;
        for _ in 0..cfg.refine_iters {
            let mid = 0.5 * (lo + hi);
            if mid <= lo || mid >= hi {
                break;
            }
            let (safe, disp, traj) = candidate(mid);
            if safe {
                lo = mid;
                best = (disp, traj);
            } else {
                hi = mid;
            }
        }
        return done(lo, best.0, best.1);
    }
    Relabel::Unsafe {
        beta_paper: Some(beta_paper),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Ego straight ahead at 2 m per step (10 m/s): position y = 2t.
    fn frame() -> GtFrame {
        GtFrame {
            frame_id: 0,
            ego_traj: (0..=15).map(|t| Vec2::new(0.0, 2.0 * t as f32)).collect(),
            ego_disp: vec![2.0; 15],
            drive_path: vec![Vec2::ZERO, Vec2::new(0.0, 60.0)],
            agents: vec![],
        }
    }

    fn cfg() -> AugmentConfig {
        AugmentConfig::paper()
    }

    #[test]
    fn paper_beta_by_hand() {
        // 15 steps of 2 m, total 30 m. First unsafe step 6 -> t_new = 5 -> 10 m / 30 m.
        assert_eq!(paper_beta(&[2.0; 15], 6), Some(1.0 / 3.0));
        assert_eq!(paper_beta(&[2.0; 15], 1), Some(0.0));
        assert_eq!(paper_beta(&[2.0; 15], 0), None);
        assert_eq!(scale_displacements(&[2.0, 4.0], 0.25), vec![0.5, 1.0]);
    }

    #[test]
    fn static_agent_on_the_path_is_paper_scaled() {
        // A parked car at (0, 13.5): ego centres at y = 12 (t=6) and 14 (t=7) are within 3 m,
        // y = 10 (t=5) is 3.5 m away. First unsafe t=6 -> t_new=5 -> β = 10/30. The scaled ego
        // stops at y = 10 at t = 15, 3.5 m from the car: safe everywhere, no refinement.
        let f = frame();
        let agent = vec![Vec2::new(0.0, 13.5); 16];
        assert_eq!(first_unsafe_step(&f.ego_traj, &agent, 3.0), Some(6));
        let Relabel::Scaled(r) = relabel(&f, &agent, &cfg()) else {
            panic!("expected a scaled relabel")
        };
        assert!(!r.refined);
        assert!((r.beta - 1.0 / 3.0).abs() < 1e-6);
        assert!((r.disp[0] - 2.0 / 3.0).abs() < 1e-6);
        assert!((r.traj[15].y - 10.0).abs() < 1e-4);
        assert!(is_safe(&r.traj, &agent, 3.0));
    }

    #[test]
    fn crossing_agent_needs_refinement() {
        // Agent crosses the path at y = 20 going left at 5 m/s, at x = 0 when t = 10 (2 s):
        // x(t) = 10 - t. The original ego (y = 2t) is at y = 18 and x_agent = 1 at t = 9 ->
        // dist sqrt(1+4) < 3: unsafe from t = 9 (t=8: x=2, y=16, dist sqrt(4+16) = 4.47).
        // Paper: t_new = 8 -> β = 16/30, ego at y = 16/15·t. At t = 15 the ego is at y = 16,
        // the agent at (-5, 20): safe; at t = 10 ego y = 10.67, agent (0, 20): safe. So the
        // paper's β is safe here.
        let f = frame();
        let agent: Vec<Vec2> = (0..=15).map(|t| Vec2::new(10.0 - t as f32, 20.0)).collect();
        assert_eq!(first_unsafe_step(&f.ego_traj, &agent, 3.0), Some(9));
        let Relabel::Scaled(r) = relabel(&f, &agent, &cfg()) else {
            panic!("expected a scaled relabel")
        };
        assert!((r.beta_paper - 16.0 / 30.0).abs() < 1e-6);
        assert!(!r.refined);

        // An agent coming head-on down the path: x = 0, y = 40 - 2t. Original ego meets it at
        // t = 10 (y = 20): dist(t) = |40 - 4t| < 3 from t = 10 (|0|), t=9 gives 4 (safe).
        // Paper: t_new = 8... dist at t=9 is 4 -> first unsafe is 10 -> t_new = 9 -> β = 18/30.
        // Scaled ego at y = 1.2t; agent 40-2t: dist = 40 - 3.2t, unsafe once t >= 11.6 (t=12:
        // 1.6 m). Refinement must lower β; even β = 0 leaves dist = 40 - 2t = 10 at t = 15: safe.
        let agent: Vec<Vec2> = (0..=15)
            .map(|t| Vec2::new(0.0, 40.0 - 2.0 * t as f32))
            .collect();
        assert_eq!(first_unsafe_step(&f.ego_traj, &agent, 3.0), Some(10));
        let Relabel::Scaled(r) = relabel(&f, &agent, &cfg()) else {
            panic!("expected a scaled relabel")
        };
        assert!((r.beta_paper - 0.6).abs() < 1e-6);
        assert!(r.refined && r.beta < r.beta_paper);
        assert!(is_safe(&r.traj, &agent, 3.0));
        // Largest safe β: 40 - 2·15 - 2·15·β >= 3 -> β <= 7/30.
        assert!((r.beta - 7.0 / 30.0).abs() < 1e-3, "{}", r.beta);
    }

    #[test]
    fn an_agent_driving_into_the_stopped_ego_is_unsafe() {
        // Head-on at 4 m/step from y = 40: reaches the origin at t = 10. Standing still does not help.
        let f = frame();
        let agent: Vec<Vec2> = (0..=15)
            .map(|t| Vec2::new(0.0, 40.0 - 4.0 * t as f32))
            .collect();
        assert!(matches!(
            relabel(&f, &agent, &cfg()),
            Relabel::Unsafe {
                beta_paper: Some(_)
            }
        ));
        // Already within d_safe at t = 0.
        let agent = vec![Vec2::new(1.0, 1.0); 16];
        assert_eq!(
            relabel(&f, &agent, &cfg()),
            Relabel::Unsafe { beta_paper: None }
        );
    }

    #[test]
    fn a_distant_agent_leaves_labels_unchanged() {
        let f = frame();
        let agent = vec![Vec2::new(20.0, 10.0); 16];
        assert_eq!(relabel(&f, &agent, &cfg()), Relabel::Unchanged);
    }
}
