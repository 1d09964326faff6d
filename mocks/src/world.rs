//! The simulated hall's ground truth: AGV trajectories on four-wheel steering, as body twists
//! over time, integrated finely into true poses.
//!
//! [`Trajectory::paper_fig15`] is the path of the paper's kinematic experiment (Fig. 15): backing
//! along a curve for 0–20 s (the camera–target distance grows), rotating in place for 20–40 s,
//! driving forward for 40–55 s (the distance shrinks). The paper gives the path only in a figure;
//! the numbers here are assumptions chosen to reproduce what it states, documented beside each.

use agvloc_fusion::kinematics::Twist;
use agvloc_fusion::motion::propagate;
use nalgebra::{Vector2, Vector3};

/// One stretch of constant commanded twist.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    /// Start, seconds.
    pub t0_s: f64,
    /// End, seconds.
    pub t1_s: f64,
    /// The commanded twist.
    pub twist: Twist,
}

/// A trajectory: a start pose and segments of commanded twist, blended with cosine ramps (a
/// drive does not jump in speed).
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// The control centre's pose at t = 0 `[x, y, θ]` (m, m, rad).
    pub start: Vector3<f64>,
    /// The segments, in order, contiguous.
    pub segments: Vec<Segment>,
    /// Duration of the speed ramps at each segment change, seconds.
    pub ramp_s: f64,
    /// Where the LED target stands (its centre), world frame, metres.
    pub target_m: Vector2<f64>,
    /// Where the camera sits on the AGV, forward of the control centre, metres.
    pub camera_forward_m: f64,
}

/// The truth at one moment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthSample {
    /// Time, seconds.
    pub t_s: f64,
    /// The control centre's pose.
    pub pose: Vector3<f64>,
    /// The body twist.
    pub twist: Twist,
}

fn blend(a: &Twist, b: &Twist, w: f64) -> Twist {
    Twist {
        vx_mps: a.vx_mps + (b.vx_mps - a.vx_mps) * w,
        vy_mps: a.vy_mps + (b.vy_mps - a.vy_mps) * w,
        omega_radps: a.omega_radps + (b.omega_radps - a.omega_radps) * w,
    }
}

impl Trajectory {
    /// Standing still at `start` for `duration_s`, the camera `camera_forward_m` ahead of the
    /// control centre, the target at the origin.
    pub fn standing(start: Vector3<f64>, duration_s: f64, camera_forward_m: f64) -> Self {
        Self {
            start,
            segments: vec![Segment {
                t0_s: 0.0,
                t1_s: duration_s,
                twist: Twist::default(),
            }],
            ramp_s: 1.0,
            target_m: Vector2::zeros(),
            camera_forward_m,
        }
    }

    /// The paper's Fig. 15 path. Assumptions: the target stands at the origin; the camera is
    /// 2.83 m forward of the control centre (the front of a 5.66 m AGV); the AGV starts facing
    /// the target with the camera 4.2 m from it; it backs at 0.25 m/s while turning at
    /// 0.6°/s (a gentle curve) for 20 s, rotates in place at 1.5°/s for 20 s (30° in all),
    /// then drives forward at 0.3 m/s for 15 s; speed changes take 1 s.
    pub fn paper_fig15() -> Self {
        let seg = |t0_s, t1_s, vx_mps, omega_dps: f64| Segment {
            t0_s,
            t1_s,
            twist: Twist {
                vx_mps,
                vy_mps: 0.0,
                omega_radps: omega_dps.to_radians(),
            },
        };
        Self {
            // Control centre 4.2 + 2.83 m from the target along +x, facing it (θ = π).
            start: Vector3::new(4.2 + 2.83, 0.0, std::f64::consts::PI),
            segments: vec![
                seg(0.0, 20.0, -0.25, 0.6),
                seg(20.0, 40.0, 0.0, 1.5),
                seg(40.0, 55.0, 0.3, 0.0),
            ],
            ramp_s: 1.0,
            target_m: Vector2::zeros(),
            camera_forward_m: 2.83,
        }
    }

    /// The same path after `settle_s` seconds of standstill at its start (the time an AGV
    /// stands after power-up while its estimators initialise).
    pub fn delayed(mut self, settle_s: f64) -> Self {
        for s in &mut self.segments {
            s.t0_s += settle_s;
            s.t1_s += settle_s;
        }
        self.segments.insert(
            0,
            Segment {
                t0_s: 0.0,
                t1_s: settle_s,
                twist: Twist::default(),
            },
        );
        self
    }

    /// Its duration, seconds.
    pub fn duration_s(&self) -> f64 {
        self.segments.last().map_or(0.0, |s| s.t1_s)
    }

    /// The twist at `t_s`: each segment's command, ramped in from the previous one over the
    /// first `ramp_s` of the segment (from standstill at t = 0), and to standstill at the end.
    pub fn twist_at(&self, t_s: f64) -> Twist {
        let still = Twist::default();
        if t_s < 0.0 || t_s >= self.duration_s() {
            return still;
        }
        let Some(i) = self.segments.iter().position(|s| t_s < s.t1_s) else {
            return still;
        };
        let s = &self.segments[i];
        let prev = if i == 0 {
            still
        } else {
            self.segments[i - 1].twist
        };
        let ramp = |x: f64| 0.5 - 0.5 * (std::f64::consts::PI * x.clamp(0.0, 1.0)).cos();
        let into = ramp((t_s - s.t0_s) / self.ramp_s);
        let mut tw = blend(&prev, &s.twist, into);
        if i + 1 == self.segments.len() {
            // Slow to a stop over the last ramp of the path.
            let out = ramp((s.t1_s - t_s) / self.ramp_s);
            tw = blend(&still, &tw, out);
        }
        tw
    }

    /// The truth every `dt_s` seconds from 0 to the end, integrated at 1 ms.
    pub fn sample(&self, dt_s: f64) -> Vec<TruthSample> {
        let step = 1e-3;
        let every = (dt_s / step).round().max(1.0) as usize;
        let n = (self.duration_s() / step).round() as usize;
        let mut pose = self.start;
        let mut out = Vec::with_capacity(n / every + 1);
        for k in 0..=n {
            let t = k as f64 * step;
            if k % every == 0 {
                out.push(TruthSample {
                    t_s: t,
                    pose,
                    twist: self.twist_at(t),
                });
            }
            // Midpoint twist over the step.
            let tw = self.twist_at(t + 0.5 * step);
            pose = propagate(&pose, &tw, step, &Vector3::zeros());
        }
        out
    }

    /// The camera's distance to the target with the AGV at `pose`, metres.
    pub fn camera_distance_m(&self, pose: &Vector3<f64>) -> f64 {
        let cam = Vector2::new(
            pose[0] + self.camera_forward_m * pose[2].cos(),
            pose[1] + self.camera_forward_m * pose[2].sin(),
        );
        (cam - self.target_m).norm()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fig15_path_does_what_the_paper_says() {
        let tr = Trajectory::paper_fig15();
        let s = tr.sample(0.1);
        assert_eq!(s.len(), 551);
        let d = |t: f64| tr.camera_distance_m(&s[(t * 10.0).round() as usize].pose);
        // Backing: the camera–target distance grows; forward: it shrinks.
        assert!(d(0.0) < d(10.0) && d(10.0) < d(20.0));
        assert!(d(55.0) < d(40.0));
        // Rotating in place (after the ramps): no translation.
        let (a, b) = (s[220].pose, s[390].pose);
        assert!((a.fixed_rows::<2>(0) - b.fixed_rows::<2>(0)).norm() < 1e-9);
        assert!((b[2] - a[2] - 1.5f64.to_radians() * 17.0).abs() < 1e-6);
        // The target stays within the camera's valid range (3.5–10 m) all along.
        for x in &s {
            let dist = tr.camera_distance_m(&x.pose);
            assert!((3.5..=10.0).contains(&dist), "{dist} m at {} s", x.t_s);
        }
        // It starts and ends at standstill, and moves in between.
        assert_eq!(s[0].twist, Twist::default());
        assert_eq!(s[550].twist, Twist::default());
        assert!(s[100].twist.vx_mps < -0.2);
    }

    #[test]
    fn integration_has_converged() {
        // The same path integrated ten times finer ends within 0.1 mm.
        let tr = Trajectory::paper_fig15();
        let coarse = tr.sample(0.1).last().map(|s| s.pose).unwrap();
        let mut fine = tr.start;
        let step = 1e-4;
        let n = (tr.duration_s() / step).round() as usize;
        for k in 0..n {
            let t = k as f64 * step;
            fine = propagate(&fine, &tr.twist_at(t + 0.5 * step), step, &Vector3::zeros());
        }
        assert!(
            (coarse - fine).fixed_rows::<2>(0).norm() < 1e-4,
            "{coarse} vs {fine}"
        );
    }
}
