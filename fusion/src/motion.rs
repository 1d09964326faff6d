//! The AGV's planar motion on its body twist (docs/design.md §3.10, §3.14): a four-wheel-steering
//! vehicle moves forward (vx), sideways (vy) and turns (ω); the paper's `[v, w]` is `vy = 0`.

use crate::kinematics::Twist;
use crate::sr_cdkf::wrap;
use nalgebra::Vector3;

/// The pose `[x, y, θ]` after `dt` seconds at body twist `twist`, integrated at the midpoint
/// heading (exact for constant ω and straight motion, second order otherwise), plus the
/// additive process noise `w` (metres, metres, radians).
pub fn propagate(pose: &Vector3<f64>, twist: &Twist, dt: f64, w: &Vector3<f64>) -> Vector3<f64> {
    let th = pose[2] + 0.5 * twist.omega_radps * dt;
    let (s, c) = th.sin_cos();
    Vector3::new(
        pose[0] + (twist.vx_mps * c - twist.vy_mps * s) * dt + w[0],
        pose[1] + (twist.vx_mps * s + twist.vy_mps * c) * dt + w[1],
        wrap(pose[2] + twist.omega_radps * dt + w[2]),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sideways_and_turning_motion() {
        let z = Vector3::zeros();
        // Crab left at 0.2 m/s for 1 s, facing +y: moves along −x.
        let p = propagate(
            &Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2),
            &Twist {
                vx_mps: 0.0,
                vy_mps: 0.2,
                omega_radps: 0.0,
            },
            1.0,
            &z,
        );
        assert!((p[0] + 0.2).abs() < 1e-12 && p[1].abs() < 1e-12);
        // A full circle in 100 steps comes back near the start (midpoint rule: second order).
        let t = Twist {
            vx_mps: 1.0,
            vy_mps: 0.0,
            omega_radps: std::f64::consts::TAU / 10.0,
        };
        let mut q = Vector3::zeros();
        for _ in 0..100 {
            q = propagate(&q, &t, 0.1, &z);
        }
        assert!(q.fixed_rows::<2>(0).norm() < 1e-2, "{q}");
        assert!(wrap(q[2]).abs() < 1e-9);
    }
}
