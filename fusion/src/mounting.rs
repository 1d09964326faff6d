//! Where the camera's rotation centre sits on the AGV (docs/design.md §3.6–3.7): vision measures the
//! rotation centre's pose, the PLC wants the control centre's. Both share the AGV's yaw; the
//! rotation centre is at `offset` in the AGV's body frame (x forward, y left) from the control
//! centre, the (a, b) = (ρ cos θ_t, ρ sin θ_t) of the control-centre calibration.

use nalgebra::{Matrix3, Vector2, Vector3};

/// The rotation centre's place on the AGV.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mounting {
    /// The rotation centre in the body frame of the control centre, metres.
    pub rotation_centre_body_m: Vector2<f64>,
}

impl Mounting {
    /// A rotation centre `forward_m` ahead of the control centre on the AGV's axis.
    pub fn forward(forward_m: f64) -> Self {
        Self {
            rotation_centre_body_m: Vector2::new(forward_m, 0.0),
        }
    }

    fn jacobian(&self, yaw: f64, sign: f64) -> Matrix3<f64> {
        let (s, c) = yaw.sin_cos();
        let (a, b) = (
            self.rotation_centre_body_m[0],
            self.rotation_centre_body_m[1],
        );
        // d/dθ of R(θ)·(a, b) is (−a s − b c, a c − b s).
        Matrix3::new(
            1.0,
            0.0,
            sign * (-a * s - b * c),
            0.0,
            1.0,
            sign * (a * c - b * s),
            0.0,
            0.0,
            1.0,
        )
    }

    /// The control centre's pose and covariance from the rotation centre's.
    pub fn to_control_centre(
        &self,
        rotation_centre: &Vector3<f64>,
        cov: &Matrix3<f64>,
    ) -> (Vector3<f64>, Matrix3<f64>) {
        let yaw = rotation_centre[2];
        let o = nalgebra::Rotation2::new(yaw) * self.rotation_centre_body_m;
        let j = self.jacobian(yaw, -1.0);
        (
            Vector3::new(rotation_centre[0] - o[0], rotation_centre[1] - o[1], yaw),
            j * cov * j.transpose(),
        )
    }

    /// The rotation centre's pose from the control centre's.
    pub fn to_rotation_centre(&self, control_centre: &Vector3<f64>) -> Vector3<f64> {
        let yaw = control_centre[2];
        let o = nalgebra::Rotation2::new(yaw) * self.rotation_centre_body_m;
        Vector3::new(control_centre[0] + o[0], control_centre[1] + o[1], yaw)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_covariance_by_finite_differences() {
        let m = Mounting {
            rotation_centre_body_m: Vector2::new(2.83, -0.12),
        };
        let cc = Vector3::new(3.0, -1.0, 2.5);
        let rc = m.to_rotation_centre(&cc);
        // Facing 2.5 rad, 2.83 m ahead lands at 3 + 2.83 cos 2.5 + 0.12 sin 2.5.
        assert!((rc[0] - (3.0 + 2.83 * 2.5f64.cos() + 0.12 * 2.5f64.sin())).abs() < 1e-12);
        let (back, _) = m.to_control_centre(&rc, &Matrix3::identity());
        assert!((back - cc).norm() < 1e-12);
        // A yaw uncertainty moves the control centre on a circle around the rotation centre.
        let cov = Matrix3::from_diagonal(&Vector3::new(0.0, 0.0, 1e-6));
        let (_, c) = m.to_control_centre(&rc, &cov);
        let h = 1e-6;
        let plus = m
            .to_control_centre(&(rc + Vector3::new(0.0, 0.0, h)), &cov)
            .0;
        let minus = m
            .to_control_centre(&(rc - Vector3::new(0.0, 0.0, h)), &cov)
            .0;
        let d = (plus - minus) / (2.0 * h);
        let expect = d * d.transpose() * 1e-6;
        assert!((c - expect).norm() < 1e-12, "{c} vs {expect}");
    }
}
