//! The geometry the view draws, as pure functions: the frames world → AGV → platform → camera,
//! covariance ellipses, the camera's field of view and the target's board (docs/live-view.md).
//!
//! The bus carries a planar pose (x, y, yaw); heights are not measured. The view draws the
//! rotating platform at the target's centre height (the camera looks at the target roughly
//! level, docs/design.md §1), and says so in docs/live-view.md.

use agvloc_fusion::camera::Camera;
use agvloc_fusion::target::Target;
use nalgebra::{Matrix2, Matrix3, Rotation3, UnitQuaternion, Vector3};

/// A rigid transform: a rotation and a translation (metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// Translation of the child's origin in the parent, m.
    pub translation: Vector3<f64>,
    /// Rotation of the child's axes in the parent.
    pub rotation: UnitQuaternion<f64>,
}

impl Frame {
    /// A planar pose as a frame: (x, y) at height `z`, turned by `yaw` about the vertical.
    pub fn planar(x: f64, y: f64, z: f64, yaw: f64) -> Self {
        Self {
            translation: Vector3::new(x, y, z),
            rotation: UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
        }
    }

    /// The composition `self ∘ child` (child's frame expressed in self's parent).
    pub fn then(&self, child: &Frame) -> Frame {
        Frame {
            translation: self.translation + self.rotation * child.translation,
            rotation: self.rotation * child.rotation,
        }
    }

    /// Whether every number is finite.
    pub fn is_finite(&self) -> bool {
        self.translation.iter().all(|v| v.is_finite())
            && self.rotation.coords.iter().all(|v| v.is_finite())
    }
}

/// The camera's axes (x right, y down, z along the optical axis: the convention of Foxglove's
/// camera frames and of OpenCV) in the platform's (x forward along the optical axis, y left,
/// z up), for a camera that looks level.
pub fn camera_axes_in_platform() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(
        0.0, 0.0, 1.0, //
        -1.0, 0.0, 0.0, //
        0.0, -1.0, 0.0,
    ))
}

/// The camera in the platform frame: its axes as [`camera_axes_in_platform`], its centre placed
/// so that the platform's origin is the calibrated rotation centre (`rotation_centre_cam_m`,
/// the rotation centre in camera coordinates, docs/calibration.md).
pub fn camera_in_platform(rotation_centre_cam_m: &Vector3<f64>) -> Frame {
    let r = camera_axes_in_platform();
    Frame {
        translation: -(r * rotation_centre_cam_m),
        rotation: UnitQuaternion::from_rotation_matrix(&r),
    }
}

/// The platform in the AGV's frame: at the rotation centre (body frame, m) at height `z_m`,
/// turned by the pan angle plus the mounting's yaw offset (the optical axis's yaw is the AGV's
/// yaw + pan + offset, docs/vision.md).
pub fn platform_in_agv(
    rotation_centre_body_m: [f64; 2],
    z_m: f64,
    pan_rad: f64,
    yaw_offset_rad: f64,
) -> Frame {
    Frame::planar(
        rotation_centre_body_m[0],
        rotation_centre_body_m[1],
        z_m,
        pan_rad + yaw_offset_rad,
    )
}

/// A covariance ellipse in the plane: semi-axes (m, at one σ) and the major axis's direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ellipse {
    /// Semi-major axis, m (1 σ).
    pub major_m: f64,
    /// Semi-minor axis, m (1 σ).
    pub minor_m: f64,
    /// Direction of the major axis, rad from +x.
    pub angle_rad: f64,
}

/// The 1-σ ellipse of the (x, y) block of a row-major 3×3 covariance; `None` when it is not a
/// finite positive semi-definite matrix (it is then drawn as nothing, never as garbage).
pub fn ellipse(covariance: &[f64; 9]) -> Option<Ellipse> {
    let m = Matrix2::new(covariance[0], covariance[1], covariance[3], covariance[4]);
    if !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    // Halved before adding: finite entries near f64::MAX stay finite.
    let sym = m * 0.5 + m.transpose() * 0.5;
    let eig = sym.symmetric_eigen();
    if !(eig.eigenvalues.iter().chain(eig.eigenvectors.iter())).all(|v| v.is_finite()) {
        return None;
    }
    let (i_max, i_min) = if eig.eigenvalues[0] >= eig.eigenvalues[1] {
        (0, 1)
    } else {
        (1, 0)
    };
    let (l_max, l_min) = (eig.eigenvalues[i_max], eig.eigenvalues[i_min]);
    // A little negative from rounding is zero; more is not a covariance.
    let tolerance = 1e-12 * l_max.abs().max(1e-30);
    if l_min < -tolerance {
        return None;
    }
    let v = eig.eigenvectors.column(i_max);
    let e = Ellipse {
        major_m: l_max.max(0.0).sqrt(),
        minor_m: l_min.max(0.0).sqrt(),
        angle_rad: v[1].atan2(v[0]),
    };
    (e.major_m.is_finite() && e.minor_m.is_finite() && e.angle_rad.is_finite()).then_some(e)
}

/// The standard deviation of diagonal element `i` of a row-major 3×3 covariance, or NaN when
/// it is not a finite non-negative variance.
pub fn sd(covariance: &[f64; 9], i: usize) -> f64 {
    let v = covariance[i * 4];
    if v.is_finite() && v >= 0.0 {
        v.sqrt()
    } else {
        f64::NAN
    }
}

/// The camera's field of view as line segments in the camera frame: the rays through the
/// image's corners from the centre to `far_m` along the optical axis, and the image's
/// outline at `near_m` and at `far_m` (pinhole; the lens's distortion is small at the corners'
/// scale of drawing). Pairs of points, for a line list.
pub fn frustum(camera: &Camera, near_m: f64, far_m: f64) -> Vec<Vector3<f64>> {
    let (w, h) = (camera.width as f64, camera.height as f64);
    let ray = |u: f64, v: f64| {
        Vector3::new(
            (u - camera.cx) / camera.fx,
            (v - camera.cy) / camera.fy,
            1.0,
        )
    };
    let corners = [ray(0.0, 0.0), ray(w, 0.0), ray(w, h), ray(0.0, h)];
    let mut lines = Vec::with_capacity(24);
    for c in &corners {
        lines.push(Vector3::zeros());
        lines.push(c * far_m);
    }
    for d in [near_m, far_m] {
        for k in 0..4 {
            lines.push(corners[k] * d);
            lines.push(corners[(k + 1) % 4] * d);
        }
    }
    lines
}

/// The target's board: its centre, its yaw (of the board's normal) and its extent (width along
/// the board, height, depth along the normal), m.
pub fn board(target: &Target) -> (Vector3<f64>, f64, Vector3<f64>) {
    let extent = |vals: &mut dyn Iterator<Item = f64>| {
        let (lo, hi) = vals.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
        if hi >= lo {
            hi - lo
        } else {
            0.0
        }
    };
    let width = extent(&mut target.layout.iter().map(|p| p[0]));
    let height = extent(&mut target.layout.iter().map(|p| p[1]));
    let depth = extent(&mut target.depth.iter().copied());
    let yaw = target.normal[1].atan2(target.normal[0]);
    // A margin around the LEDs, as the board carries them.
    (
        target.centre_m,
        yaw,
        Vector3::new(depth.max(0.01) + 0.02, width + 0.08, height + 0.08),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_camera_looks_along_the_platform_x_and_its_centre_keeps_the_rotation_centre_at_the_origin(
    ) {
        let rc = Vector3::new(0.05, -0.02, 0.30); // rotation centre 30 cm behind the lens
        let cam = camera_in_platform(&rc);
        // The optical axis (camera z) points along platform x; camera x (right) along −y.
        let z = cam.rotation * Vector3::z();
        let x = cam.rotation * Vector3::x();
        assert!((z - Vector3::x()).norm() < 1e-12, "{z}");
        assert!((x + Vector3::y()).norm() < 1e-12, "{x}");
        // The rotation centre, a point at `rc` in camera coordinates, is the platform's origin.
        let p = cam.translation + cam.rotation * rc;
        assert!(p.norm() < 1e-12, "{p}");
    }

    #[test]
    fn the_chain_puts_the_optical_axis_at_agv_yaw_plus_pan_plus_offset() {
        let (yaw, pan, offset) = (0.3, 1.1, std::f64::consts::PI);
        let world_agv = Frame::planar(10.0, -2.0, 0.0, yaw);
        let chain = world_agv
            .then(&platform_in_agv([2.83, 0.0], 1.5, pan, offset))
            .then(&camera_in_platform(&Vector3::zeros()));
        let axis = chain.rotation * Vector3::z();
        let got = axis[1].atan2(axis[0]);
        let want = agvloc_fusion::sr_cdkf::wrap(yaw + pan + offset);
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        // The rotation centre sits 2.83 m ahead of the control centre along the AGV's heading.
        let want_xy = Vector3::new(10.0 + 2.83 * yaw.cos(), -2.0 + 2.83 * yaw.sin(), 1.5);
        assert!((chain.translation - want_xy).norm() < 1e-12);
    }

    #[test]
    fn an_ellipse_has_the_covariance_eigen_axes_and_refuses_what_is_not_a_covariance() {
        // σ 3 mm along 30°, 1 mm across.
        let (a, b, t) = (0.003f64, 0.001f64, 30f64.to_radians());
        let r = Matrix2::new(t.cos(), -t.sin(), t.sin(), t.cos());
        let c = r * Matrix2::new(a * a, 0.0, 0.0, b * b) * r.transpose();
        let cov = [
            c[(0, 0)],
            c[(0, 1)],
            0.0,
            c[(1, 0)],
            c[(1, 1)],
            0.0,
            0.0,
            0.0,
            1e-6,
        ];
        let e = ellipse(&cov).unwrap();
        assert!(
            (e.major_m - a).abs() < 1e-12 && (e.minor_m - b).abs() < 1e-12,
            "{e:?}"
        );
        let d = agvloc_fusion::sr_cdkf::wrap(e.angle_rad - t);
        assert!(
            d.abs() < 1e-9 || (d.abs() - std::f64::consts::PI).abs() < 1e-9,
            "{e:?}"
        );
        let mut nan = cov;
        nan[0] = f64::NAN;
        assert_eq!(ellipse(&nan), None);
        let huge = [
            f64::MAX,
            f64::MAX,
            0.0,
            f64::MAX,
            f64::MAX,
            0.0,
            0.0,
            0.0,
            0.0,
        ];
        if let Some(e) = ellipse(&huge) {
            assert!(e.major_m.is_finite() && e.angle_rad.is_finite(), "{e:?}");
        }
        let negative = [-1e-6, 0.0, 0.0, 0.0, 1e-6, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(ellipse(&negative), None);
        assert!(sd(&negative, 0).is_nan());
        assert!((sd(&cov, 2) - 1e-3).abs() < 1e-15);
    }

    #[test]
    fn the_field_of_view_reaches_the_image_corners() {
        let camera = Camera::default();
        let lines = frustum(&camera, 3.5, 10.0);
        assert_eq!(lines.len(), 24);
        // Every far point projects to an image corner.
        for p in lines.iter().skip(1).step_by(2).take(4) {
            let px = Vector3::new(
                camera.fx * p[0] / p[2] + camera.cx,
                camera.fy * p[1] / p[2] + camera.cy,
                0.0,
            );
            let on_corner = [0.0, camera.width as f64]
                .iter()
                .any(|&u| (px[0] - u).abs() < 1e-9)
                && [0.0, camera.height as f64]
                    .iter()
                    .any(|&v| (px[1] - v).abs() < 1e-9);
            assert!(on_corner && (p[2] - 10.0).abs() < 1e-12, "{px}");
        }
    }
}
