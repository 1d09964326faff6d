//! A short time-indexed log of body twists (zero-order hold between messages), answering
//! "how did the AGV move between t0 and t1", in the body frame at t0.

use crate::kinematics::Twist;
use crate::motion::propagate;
use crate::sr_cdkf::wrap;
use nalgebra::{Rotation2, Vector2, Vector3};
use std::collections::VecDeque;

/// The log.
#[derive(Debug, Clone)]
pub struct TwistLog {
    entries: VecDeque<(u64, Twist)>,
    keep_ns: u64,
}

impl TwistLog {
    /// A log keeping `keep_s` seconds before its newest entry.
    pub fn new(keep_s: f64) -> Self {
        Self {
            entries: VecDeque::new(),
            keep_ns: (keep_s.max(0.0) * 1e9) as u64,
        }
    }

    /// Adds the twist in force from `t_ns` on (inserted in time order if it is late; a second
    /// entry at the same time replaces the first).
    pub fn push(&mut self, t_ns: u64, twist: Twist) {
        let at = self.entries.partition_point(|e| e.0 < t_ns);
        match self.entries.get_mut(at) {
            Some(e) if e.0 == t_ns => e.1 = twist,
            _ => self.entries.insert(at, (t_ns, twist)),
        }
        let newest = self.entries.back().map_or(0, |e| e.0);
        let horizon = newest.saturating_sub(self.keep_ns);
        // Keep the entry in force at the horizon.
        while self.entries.len() > 1 && self.entries[1].0 <= horizon {
            self.entries.pop_front();
        }
    }

    /// Restates what is in force from `from_ns` on: every stretch of it is passed through `f`
    /// (a telegram that says what the speeds were since `from_ns`, arriving after messages
    /// that were logged with the speeds before it).
    pub fn restate_from(&mut self, from_ns: u64, f: impl Fn(Twist) -> Twist) {
        let a = self.at(from_ns);
        self.push(from_ns, a);
        for e in self.entries.iter_mut() {
            if e.0 >= from_ns {
                e.1 = f(e.1);
            }
        }
    }

    /// The twist in force at `t_ns` (standstill before the first entry).
    pub fn at(&self, t_ns: u64) -> Twist {
        let i = self.entries.partition_point(|e| e.0 <= t_ns);
        if i == 0 {
            Twist::default()
        } else {
            self.entries[i - 1].1
        }
    }

    /// The motion from `t0_ns` to `t1_ns` (`t1 ≥ t0`) as `[Δx, Δy, Δθ]` in the body frame at
    /// `t0`, integrating each held twist over its stretch.
    pub fn motion(&self, t0_ns: u64, t1_ns: u64) -> Vector3<f64> {
        let mut pose = Vector3::zeros();
        let mut t = t0_ns;
        let z = Vector3::zeros();
        while t < t1_ns {
            let i = self.entries.partition_point(|e| e.0 <= t);
            let next = self.entries.get(i).map_or(t1_ns, |e| e.0.min(t1_ns));
            let twist = self.at(t);
            pose = propagate(&pose, &twist, (next - t) as f64 * 1e-9, &z);
            t = next;
        }
        pose
    }
}

/// `pose ⊕ motion`: the pose reached by moving `motion` (in the body frame of `pose`).
pub fn compose(pose: &Vector3<f64>, motion: &Vector3<f64>) -> Vector3<f64> {
    let d = Rotation2::new(pose[2]) * Vector2::new(motion[0], motion[1]);
    Vector3::new(pose[0] + d[0], pose[1] + d[1], wrap(pose[2] + motion[2]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tw(vx: f64, w: f64) -> Twist {
        Twist {
            vx_mps: vx,
            vy_mps: 0.0,
            omega_radps: w,
        }
    }

    #[test]
    fn motion_integrates_held_twists_and_composes() {
        let mut log = TwistLog::new(10.0);
        log.push(1_000_000_000, tw(1.0, 0.0));
        log.push(3_000_000_000, tw(0.0, 0.5));
        log.push(2_000_000_000, tw(0.5, 0.0)); // late, inserted in order
                                               // 1→2 s at 1 m/s, 2→3 s at 0.5 m/s, 3→4 s turning 0.5 rad.
        let m = log.motion(0, 4_000_000_000);
        assert!((m - Vector3::new(1.5, 0.0, 0.5)).norm() < 1e-12, "{m}");
        let p = compose(&Vector3::new(1.0, 1.0, std::f64::consts::FRAC_PI_2), &m);
        assert!((p - Vector3::new(1.0, 2.5, std::f64::consts::FRAC_PI_2 + 0.5)).norm() < 1e-12);
        // Old entries go, but the one in force at the horizon stays.
        let mut log = TwistLog::new(1.0);
        for k in 0..50u64 {
            log.push(k * 100_000_000, tw(k as f64, 0.0));
        }
        assert_eq!(log.at(3_950_000_000).vx_mps, 39.0);
        assert!(log.entries.len() <= 12);
    }
}
