//! The pinhole camera with OpenCV's Brown–Conrady distortion `[k1, k2, p1, p2, k3]` (docs/design.md §3):
//! projection of camera-frame points to pixels, its Jacobians, and iterative undistortion.
//! Camera frame as OpenCV's: x right, y down, z forward.

use nalgebra::{Matrix2, Matrix2x3, Vector2, Vector3};

/// Intrinsics and distortion (`camera.toml`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Focal lengths, px.
    pub fx: f64,
    /// Focal length in y, px.
    pub fy: f64,
    /// Principal point, px.
    pub cx: f64,
    /// Principal point row, px.
    pub cy: f64,
    /// `[k1, k2, p1, p2, k3]`, OpenCV's order.
    pub distortion: [f64; 5],
}

impl Default for Camera {
    /// docs/design.md §5's camera: 2560×2048, f = 3826 px (37° horizontal field), centred, no distortion.
    fn default() -> Self {
        Self {
            width: 2560,
            height: 2048,
            fx: 3826.0,
            fy: 3826.0,
            cx: 1280.0,
            cy: 1024.0,
            distortion: [0.0; 5],
        }
    }
}

impl Camera {
    /// Distorts normalised coordinates `(x, y) = (X/Z, Y/Z)`.
    pub fn distort(&self, n: Vector2<f64>) -> Vector2<f64> {
        let [k1, k2, p1, p2, k3] = self.distortion;
        let (x, y) = (n[0], n[1]);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        Vector2::new(
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// The Jacobian of [`Camera::distort`] at `n`.
    pub fn distort_jacobian(&self, n: Vector2<f64>) -> Matrix2<f64> {
        let [k1, k2, p1, p2, k3] = self.distortion;
        let (x, y) = (n[0], n[1]);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        // d(radial)/d(r2)
        let dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2);
        Matrix2::new(
            radial + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x,
            2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y,
            2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y,
            radial + 2.0 * y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x,
        )
    }

    /// Pixel of distorted normalised coordinates.
    pub fn to_pixel(&self, d: Vector2<f64>) -> Vector2<f64> {
        Vector2::new(self.fx * d[0] + self.cx, self.fy * d[1] + self.cy)
    }

    /// Projects a camera-frame point to its pixel (`None` behind the camera).
    pub fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        (p[2] > 1e-9).then(|| self.to_pixel(self.distort(Vector2::new(p[0] / p[2], p[1] / p[2]))))
    }

    /// The pixel of a camera-frame point and the Jacobian of the pixel with respect to the
    /// point (`None` behind the camera).
    pub fn project_with_jacobian(
        &self,
        p: &Vector3<f64>,
    ) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        if p[2] <= 1e-9 {
            return None;
        }
        let iz = 1.0 / p[2];
        let n = Vector2::new(p[0] * iz, p[1] * iz);
        let dn = Matrix2x3::new(iz, 0.0, -p[0] * iz * iz, 0.0, iz, -p[1] * iz * iz);
        let f = Matrix2::new(self.fx, 0.0, 0.0, self.fy);
        let j = f * self.distort_jacobian(n) * dn;
        Some((self.to_pixel(self.distort(n)), j))
    }

    /// Normalised undistorted coordinates of a pixel: the inverse of distortion by Newton's
    /// method (a few iterations converge to 1e-12 for lenses of this class). `None` if it does
    /// not converge (a pixel far outside the calibrated field).
    pub fn undistort(&self, px: &Vector2<f64>) -> Option<Vector2<f64>> {
        let d = Vector2::new((px[0] - self.cx) / self.fx, (px[1] - self.cy) / self.fy);
        if self.distortion == [0.0; 5] {
            return Some(d);
        }
        let mut n = d;
        for _ in 0..20 {
            let r = self.distort(n) - d;
            if r.norm() < 1e-14 {
                return Some(n);
            }
            let step = self.distort_jacobian(n).try_inverse()? * r;
            n -= step;
        }
        ((self.distort(n) - d).norm() < 1e-10).then_some(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn lens() -> Camera {
        Camera {
            distortion: [-0.12, 0.08, 0.0007, -0.0004, -0.02],
            ..Camera::default()
        }
    }

    #[test]
    fn opencv_reference_projection() {
        // cv2.projectPoints([[0.3, -0.2, 5.0]], rvec 0, tvec 0, K(3826, 1280, 1024),
        // dist(-0.12, 0.08, 0.0007, -0.0004, -0.02)) written out by hand from OpenCV's model:
        let c = lens();
        let (x, y) = (0.06f64, -0.04f64);
        let r2 = x * x + y * y;
        let radial = 1.0 - 0.12 * r2 + 0.08 * r2 * r2 - 0.02 * r2 * r2 * r2;
        let xd = x * radial + 2.0 * 0.0007 * x * y - 0.0004 * (r2 + 2.0 * x * x);
        let yd = y * radial + 0.0007 * (r2 + 2.0 * y * y) - 2.0 * 0.0004 * x * y;
        let p = c.project(&Vector3::new(0.3, -0.2, 5.0)).unwrap();
        assert!((p - Vector2::new(3826.0 * xd + 1280.0, 3826.0 * yd + 1024.0)).norm() < 1e-9);
        assert!(c.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
    }

    proptest! {
        #[test]
        fn undistortion_inverts_distortion(u in 0.0f64..2560.0, v in 0.0f64..2048.0) {
            let c = lens();
            let n = c.undistort(&Vector2::new(u, v)).unwrap();
            let back = c.to_pixel(c.distort(n));
            prop_assert!((back - Vector2::new(u, v)).norm() < 1e-8);
        }

        #[test]
        fn the_jacobian_is_the_derivative(x in -1.0f64..1.0, y in -1.0f64..1.0, z in 3.0f64..10.0) {
            let c = lens();
            let p = Vector3::new(x, y, z);
            let (_, j) = c.project_with_jacobian(&p).unwrap();
            let h = 1e-6;
            for k in 0..3 {
                let mut a = p; a[k] += h;
                let mut b = p; b[k] -= h;
                let d = (c.project(&a).unwrap() - c.project(&b).unwrap()) / (2.0 * h);
                prop_assert!((d - j.column(k)).norm() < 1e-4 * (1.0 + d.norm()), "{} vs {}", d, j.column(k));
            }
        }
    }
}
