//! Four-wheel-steering odometry (docs/design.md §3.14): the body twist (vx, vy, ω) at the control centre
//! from four steering angles and wheel speeds, by least squares over the eight rigid-body
//! equations
//!
//! ```text
//! vx − ω·y_i = s_i cos δ_i        vy + ω·x_i = s_i sin δ_i        (i = FL, FR, RL, RR)
//! ```
//!
//! A rigid body with four rolling wheels satisfies them exactly; the residual measures how far
//! the wheels disagree (slip, a bad steering sensor) and sets the twist's covariance.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

/// A wheel's position relative to the control centre, metres (x forward, y left).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wheel {
    /// Name (FL, FR, RL, RR).
    pub name: &'static str,
    /// Forward of the control centre, m.
    pub x_m: f64,
    /// Left of the control centre, m.
    pub y_m: f64,
}

/// The four wheels, in the order of the PLC telegram: FL, FR, RL, RR.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geometry {
    /// The wheels.
    pub wheels: [Wheel; 4],
}

/// The geometry cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    /// A coordinate is NaN or infinite.
    #[error("wheel {0}: position is not a finite number")]
    NotFinite(&'static str),
    /// All wheels on one point or one line through the centre: ω is not observable.
    #[error("the wheels do not span the plane: ω cannot be observed from them")]
    Degenerate,
    /// A wheel further from the control centre than any AGV is long.
    #[error(
        "wheel {wheel}: ({x_m} m, {y_m} m) is more than {max} m from the control centre; positions are in millimetres",
        max = MAX_WHEEL_DISTANCE_M
    )]
    TooFar {
        /// The wheel.
        wheel: &'static str,
        /// Its x, m.
        x_m: f64,
        /// Its y, m.
        y_m: f64,
    },
    /// Every wheel within a few centimetres of the control centre: a file written in metres.
    #[error(
        "the wheels are at most {span_m} m from the control centre, less than {min} m: is the file in metres? positions are in millimetres (x_mm = 2830.0 for 2.83 m)",
        min = MIN_WHEEL_SPAN_M
    )]
    TooSmall {
        /// The largest distance of a wheel from the centre, m.
        span_m: f64,
    },
}

/// No wheel of a real AGV is further than this from its control centre (the agvloc AGV's are
/// about 2.9 m): beyond it the geometry is a typo or a unit error.
pub const MAX_WHEEL_DISTANCE_M: f64 = 50.0;
/// Some wheel of a real AGV is further than this from its control centre.
pub const MIN_WHEEL_SPAN_M: f64 = 0.1;

impl Geometry {
    /// A geometry from four (x, y) positions in metres, FL, FR, RL, RR.
    pub fn new(positions_m: [(f64, f64); 4]) -> Result<Self, GeometryError> {
        const NAMES: [&str; 4] = ["FL", "FR", "RL", "RR"];
        let mut wheels = [Wheel {
            name: "",
            x_m: 0.0,
            y_m: 0.0,
        }; 4];
        for (i, (x, y)) in positions_m.into_iter().enumerate() {
            if !x.is_finite() || !y.is_finite() {
                return Err(GeometryError::NotFinite(NAMES[i]));
            }
            if x.hypot(y) > MAX_WHEEL_DISTANCE_M {
                return Err(GeometryError::TooFar {
                    wheel: NAMES[i],
                    x_m: x,
                    y_m: y,
                });
            }
            wheels[i] = Wheel {
                name: NAMES[i],
                x_m: x,
                y_m: y,
            };
        }
        let span_m = wheels
            .iter()
            .map(|w| w.x_m.hypot(w.y_m))
            .fold(0.0, f64::max);
        if span_m < MIN_WHEEL_SPAN_M {
            return Err(GeometryError::TooSmall { span_m });
        }
        let g = Self { wheels };
        // AᵀA must be well conditioned; its determinant is 16·Σ(r_i²) − 4·(Σx)² − 4·(Σy)².
        let n = g.normal_matrix();
        let det = n.determinant();
        if !det.is_finite() || det < 1e-9 {
            return Err(GeometryError::Degenerate);
        }
        Ok(g)
    }

    /// A symmetric rectangle: wheelbase and track in metres, centred on the control centre.
    pub fn rectangle(wheelbase_m: f64, track_m: f64) -> Result<Self, GeometryError> {
        let (a, b) = (wheelbase_m / 2.0, track_m / 2.0);
        Self::new([(a, b), (a, -b), (-a, b), (-a, -b)])
    }

    /// The design matrix A (8×3) of the eight equations.
    fn design(&self) -> SMatrix<f64, 8, 3> {
        let mut a = SMatrix::<f64, 8, 3>::zeros();
        for (i, w) in self.wheels.iter().enumerate() {
            a[(2 * i, 0)] = 1.0;
            a[(2 * i, 2)] = -w.y_m;
            a[(2 * i + 1, 1)] = 1.0;
            a[(2 * i + 1, 2)] = w.x_m;
        }
        a
    }

    fn normal_matrix(&self) -> Matrix3<f64> {
        let a = self.design();
        a.transpose() * a
    }

    /// The wheel speeds and steering angles a rigid twist produces (the inverse kinematics,
    /// for simulation): per wheel (steer angle rad, speed m/s), the angle in (−π/2, π/2]
    /// with the speed's sign carrying the direction, as a 4WS drive steers.
    pub fn wheel_commands(&self, twist: Twist) -> [(f64, f64); 4] {
        self.wheels.map(|w| {
            let vx = twist.vx_mps - twist.omega_radps * w.y_m;
            let vy = twist.vy_mps + twist.omega_radps * w.x_m;
            let speed = vx.hypot(vy);
            if speed < 1e-12 {
                return (0.0, 0.0);
            }
            let mut angle = vy.atan2(vx);
            let mut s = speed;
            if angle > std::f64::consts::FRAC_PI_2 {
                angle -= std::f64::consts::PI;
                s = -s;
            } else if angle <= -std::f64::consts::FRAC_PI_2 {
                angle += std::f64::consts::PI;
                s = -s;
            }
            (angle, s)
        })
    }
}

/// A planar body twist at the control centre.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Twist {
    /// Forward velocity, m/s.
    pub vx_mps: f64,
    /// Leftward velocity, m/s.
    pub vy_mps: f64,
    /// Yaw rate, rad/s, counter-clockwise.
    pub omega_radps: f64,
}

/// Settings of the odometry solver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryConfig {
    /// Standard deviation of one wheel-velocity component from speed and steering noise, m/s:
    /// the floor of the twist covariance when the wheels agree.
    pub wheel_sigma_mps: f64,
    /// An RMS residual above this flags slip, m/s.
    pub slip_residual_mps: f64,
    /// A single wheel's residual above this flags that wheel's data as bad, m/s.
    pub bad_wheel_residual_mps: f64,
}

impl Default for OdometryConfig {
    /// A floor of 2 mm/s per component (it only keeps four wheels that happen to agree from
    /// being taken as exact: the covariance comes from the residual, and the fusion node
    /// averages that over the run), slip at 5 cm/s RMS, a bad wheel at 20 cm/s.
    fn default() -> Self {
        Self {
            wheel_sigma_mps: 0.002,
            slip_residual_mps: 0.05,
            bad_wheel_residual_mps: 0.20,
        }
    }
}

/// The solved twist and what the residual says about it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Odometry {
    /// The least-squares twist.
    pub twist: Twist,
    /// Covariance of (vx, vy, ω), SI units squared.
    pub covariance: Matrix3<f64>,
    /// RMS of the eight residuals, m/s.
    pub residual_rms_mps: f64,
    /// Residual magnitude per wheel, m/s.
    pub wheel_residual_mps: [f64; 4],
    /// The RMS residual exceeds the slip threshold.
    pub slip: bool,
    /// The wheel whose residual is beyond the bad-wheel threshold, the worst one.
    pub bad_wheel: Option<usize>,
}

/// Solves the twist from steering angles (rad) and speeds (m/s), wheels FL, FR, RL, RR.
pub fn solve(
    geometry: &Geometry,
    steer_rad: [f64; 4],
    speed_mps: [f64; 4],
    config: &OdometryConfig,
) -> Odometry {
    let a = geometry.design();
    let mut b = SVector::<f64, 8>::zeros();
    for i in 0..4 {
        b[2 * i] = speed_mps[i] * steer_rad[i].cos();
        b[2 * i + 1] = speed_mps[i] * steer_rad[i].sin();
    }
    let n = a.transpose() * a;
    // `Geometry::new` guarantees `n` is positive definite.
    let n_inv = n.try_inverse().unwrap_or_else(Matrix3::zeros);
    let x: Vector3<f64> = n_inv * (a.transpose() * b);
    let r = b - a * x;
    let rss = r.norm_squared();
    let residual_rms_mps = (rss / 8.0).sqrt();
    // σ² from the residual (8 equations, 3 unknowns), never below the configured floor.
    let sigma2 = (rss / 5.0).max(config.wheel_sigma_mps.powi(2));
    let wheel_residual_mps = [0, 1, 2, 3].map(|i| r[2 * i].hypot(r[2 * i + 1]));
    let bad_wheel = (0..4)
        .filter(|&i| wheel_residual_mps[i] > config.bad_wheel_residual_mps)
        .max_by(|&i, &j| wheel_residual_mps[i].total_cmp(&wheel_residual_mps[j]));
    Odometry {
        twist: Twist {
            vx_mps: x[0],
            vy_mps: x[1],
            omega_radps: x[2],
        },
        covariance: n_inv * sigma2,
        residual_rms_mps,
        wheel_residual_mps,
        slip: residual_rms_mps > config.slip_residual_mps,
        bad_wheel,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn agv() -> Geometry {
        Geometry::rectangle(4.0, 1.6).unwrap()
    }

    #[test]
    fn straight_crab_and_rotation_in_place() {
        let g = agv();
        let c = OdometryConfig::default();
        let o = solve(&g, [0.0; 4], [0.5; 4], &c);
        assert!((o.twist.vx_mps - 0.5).abs() < 1e-12 && o.twist.omega_radps.abs() < 1e-12);
        let crab = 30f64.to_radians();
        let o = solve(&g, [crab; 4], [0.4; 4], &c);
        assert!((o.twist.vx_mps - 0.4 * crab.cos()).abs() < 1e-12);
        assert!((o.twist.vy_mps - 0.4 * crab.sin()).abs() < 1e-12);
        // Rotate in place at 0.1 rad/s: each wheel tangent to the circle through it.
        let cmds = g.wheel_commands(Twist {
            omega_radps: 0.1,
            ..Default::default()
        });
        let o = solve(&g, cmds.map(|c| c.0), cmds.map(|c| c.1), &c);
        assert!((o.twist.omega_radps - 0.1).abs() < 1e-12);
        assert!(o.twist.vx_mps.abs() < 1e-12 && o.twist.vy_mps.abs() < 1e-12);
        assert!(!o.slip && o.bad_wheel.is_none());
    }

    #[test]
    fn a_slipping_wheel_is_flagged_and_named() {
        let g = agv();
        let mut speeds = [0.5; 4];
        speeds[2] = 0.9; // RL spins
        let o = solve(&g, [0.0; 4], speeds, &OdometryConfig::default());
        assert!(o.slip);
        assert_eq!(o.bad_wheel, Some(2));
        assert!(
            o.covariance[(0, 0)] > 1e-4,
            "disagreement widens the covariance"
        );
    }

    #[test]
    fn degenerate_geometry_is_refused() {
        assert_eq!(
            Geometry::new([(0.0, 0.0); 4]),
            Err(GeometryError::TooSmall { span_m: 0.0 })
        );
        // All four on one point away from the centre: ω and the sideways speed mix.
        assert_eq!(
            Geometry::new([(1.0, 0.0); 4]),
            Err(GeometryError::Degenerate)
        );
        assert_eq!(
            Geometry::new([(f64::NAN, 0.0), (1.0, 1.0), (1.0, -1.0), (-1.0, 0.0)]),
            Err(GeometryError::NotFinite("FL"))
        );
        // A typo of 1e300 mm used to give NaN twists with no error.
        let e = Geometry::new([(1e297, 0.8), (2.0, -0.8), (-2.0, 0.8), (-2.0, -0.8)]);
        assert!(
            matches!(e, Err(GeometryError::TooFar { wheel: "FL", .. })),
            "{e:?}"
        );
        // An agv.toml in metres (x_mm = 2.0): 2 mm from the centre.
        let e = Geometry::rectangle(0.004, 0.0016).unwrap_err();
        assert!(e.to_string().contains("metres"), "{e}");
    }

    proptest! {
        /// The inverse kinematics of any twist solves back to that twist with zero residual.
        #[test]
        fn wheel_commands_invert_exactly(vx in -1.5f64..1.5, vy in -1.0f64..1.0, w in -0.3f64..0.3) {
            let g = agv();
            let t = Twist { vx_mps: vx, vy_mps: vy, omega_radps: w };
            let cmds = g.wheel_commands(t);
            for (a, _) in cmds { prop_assert!(a > -std::f64::consts::FRAC_PI_2 - 1e-12 && a <= std::f64::consts::FRAC_PI_2 + 1e-12); }
            let o = solve(&g, cmds.map(|c| c.0), cmds.map(|c| c.1), &OdometryConfig::default());
            prop_assert!((o.twist.vx_mps - vx).abs() < 1e-9);
            prop_assert!((o.twist.vy_mps - vy).abs() < 1e-9);
            prop_assert!((o.twist.omega_radps - w).abs() < 1e-9);
            prop_assert!(o.residual_rms_mps < 1e-9);
        }
    }
}
