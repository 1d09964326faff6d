//! Camera pose from LED–pixel correspondences (docs/design.md §3.3): EPnP (Lepetit, Moreno-Noguer & Fua
//! 2009) on undistorted points for a start, then Levenberg–Marquardt on the reprojection error
//! in pixels (the maximum-likelihood pose under Gaussian centre noise), and the pose covariance
//! `(JᵀJ)⁻¹σ²` with σ from the residuals.
//!
//! The pose maps world to camera: `X_cam = R·X_world + t` (OpenCV's convention).

use crate::camera::Camera;
use nalgebra::{
    Matrix3, Matrix6, Rotation3, SMatrix, SVector, SymmetricEigen, Vector2, Vector3, Vector6,
};

/// A camera pose, world → camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Rotation.
    pub r: Rotation3<f64>,
    /// Translation, m.
    pub t: Vector3<f64>,
}

impl Pose {
    /// A point of the world in the camera frame.
    pub fn to_camera(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.r * p + self.t
    }

    /// The camera's centre in the world, `−Rᵀt`.
    pub fn camera_centre(&self) -> Vector3<f64> {
        -(self.r.inverse() * self.t)
    }

    /// The yaw of the optical axis `Rᵀ·[0, 0, 1]` in the world (about z, from +x), rad.
    pub fn optical_axis_yaw(&self) -> f64 {
        let a = self.r.inverse() * Vector3::z();
        a[1].atan2(a[0])
    }

    /// OpenCV's rotation vector (axis × angle).
    pub fn rvec(&self) -> Vector3<f64> {
        self.r.scaled_axis()
    }

    /// The camera looking from `centre` (world) along yaw, pitch (about the camera's right
    /// axis, up positive) and roll (about the optical axis), radians; z is up.
    pub fn looking(centre: Vector3<f64>, yaw: f64, pitch: f64, roll: f64) -> Self {
        let d = Vector3::new(
            yaw.cos() * pitch.cos(),
            yaw.sin() * pitch.cos(),
            pitch.sin(),
        );
        let right = d.cross(&Vector3::z()).normalize();
        let down = d.cross(&right);
        // Rows: the camera's axes in world coordinates.
        let base = Matrix3::from_rows(&[right.transpose(), down.transpose(), d.transpose()]);
        let r = Rotation3::from_axis_angle(&Vector3::z_axis(), roll)
            * Rotation3::from_matrix_unchecked(base);
        Self {
            r,
            t: -(r * centre),
        }
    }
}

/// A pose could not be found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PnpError {
    /// Too few correspondences.
    #[error("{0} points: a pose needs at least {1}")]
    TooFew(usize, usize),
    /// The points are (nearly) collinear or otherwise give no unique pose.
    #[error("the points give no unique pose (degenerate geometry)")]
    Degenerate,
    /// A pixel could not be undistorted, or a value is not finite.
    #[error("pixel {0} cannot be undistorted")]
    BadPixel(usize),
    /// The optimisation put the target behind the camera or did not converge.
    #[error("no convergence: {0}")]
    NoConvergence(&'static str),
}

/// The refined pose and its quality.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSolution {
    /// The pose.
    pub pose: Pose,
    /// RMS reprojection error, px.
    pub rms_px: f64,
    /// Covariance of the pose parameters `[δθ (rad, left perturbation, world frame), δt (m)]`.
    pub cov: Matrix6<f64>,
    /// Levenberg–Marquardt iterations.
    pub iterations: usize,
}

fn kabsch(world: &[Vector3<f64>], cam: &[Vector3<f64>]) -> Option<Pose> {
    let n = world.len() as f64;
    let cw = world.iter().sum::<Vector3<f64>>() / n;
    let cc = cam.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (w, c) in world.iter().zip(cam) {
        h += (c - cc) * (w - cw).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * vt;
    let rot = Rotation3::from_matrix_unchecked(r);
    Some(Pose {
        r: rot,
        t: cc - rot * cw,
    })
}

/// EPnP's linear system: the control points (world), each point's barycentric coordinates,
/// and MᵀM.
struct EpnpSystem {
    ctrl: [Vector3<f64>; 4],
    alphas: Vec<[f64; 4]>,
    mtm: SMatrix<f64, 12, 12>,
}

fn epnp_system(
    world: &[Vector3<f64>],
    normalised: &[Vector2<f64>],
) -> Result<EpnpSystem, PnpError> {
    let n = world.len();
    if n < 4 || normalised.len() != n {
        return Err(PnpError::TooFew(n, 4));
    }
    // Control points: the centroid and the principal axes.
    let c0 = world.iter().sum::<Vector3<f64>>() / n as f64;
    let mut cov = Matrix3::zeros();
    for p in world {
        cov += (p - c0) * (p - c0).transpose();
    }
    let eig = SymmetricEigen::new(cov / n as f64);
    let mut ctrl = [c0; 4];
    for k in 0..3 {
        let s = eig.eigenvalues[k].max(0.0).sqrt();
        if s < 1e-9 {
            return Err(PnpError::Degenerate);
        }
        ctrl[k + 1] = c0 + eig.eigenvectors.column(k) * s;
    }
    let basis = Matrix3::from_columns(&[ctrl[1] - c0, ctrl[2] - c0, ctrl[3] - c0]);
    let inv = basis.try_inverse().ok_or(PnpError::Degenerate)?;
    let alphas: Vec<[f64; 4]> = world
        .iter()
        .map(|p| {
            let a = inv * (p - c0);
            [1.0 - a.sum(), a[0], a[1], a[2]]
        })
        .collect();
    // MᵀM, accumulated row pair by row pair. Each row has 8 non-zeros (a_j at 3j or 3j+1,
    // −a_j·u or −a_j·v at 3j+2): only those products are added.
    let mut mtm = SMatrix::<f64, 12, 12>::zeros();
    for (a, q) in alphas.iter().zip(normalised) {
        for (axis, coord) in [(0usize, q[0]), (1, q[1])] {
            let mut idx = [0usize; 8];
            let mut val = [0.0f64; 8];
            for j in 0..4 {
                idx[2 * j] = 3 * j + axis;
                val[2 * j] = a[j];
                idx[2 * j + 1] = 3 * j + 2;
                val[2 * j + 1] = -a[j] * coord;
            }
            for r in 0..8 {
                for c in 0..8 {
                    mtm[(idx[r], idx[c])] += val[r] * val[c];
                }
            }
        }
    }
    Ok(EpnpSystem { ctrl, alphas, mtm })
}

/// The eigenvectors of the four smallest eigenvalues of MᵀM (ascending), by block inverse
/// iteration and a Rayleigh–Ritz step on the 4-dimensional subspace: a few 12×12 triangular
/// solves instead of a full eigen-decomposition.
fn smallest_four(mtm: &SMatrix<f64, 12, 12>) -> Option<[SVector<f64, 12>; 4]> {
    let shift = mtm.trace() * 1e-12 + 1e-300;
    let chol = (mtm + SMatrix::<f64, 12, 12>::identity() * shift).cholesky()?;
    // A start with a component along every direction.
    let mut x = SMatrix::<f64, 12, 4>::from_fn(|r, c| {
        ((r * 7 + c * 3 + 1) % 11) as f64 - 5.0 + 0.1 * c as f64
    });
    for _ in 0..4 {
        let y = chol.solve(&x);
        x = y.qr().q();
        if !x.iter().all(|v| v.is_finite()) {
            return None;
        }
    }
    let small = x.transpose() * mtm * x;
    let eig = SymmetricEigen::new(small);
    let mut idx = [0usize, 1, 2, 3];
    idx.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    Some(std::array::from_fn(|k| x * eig.eigenvectors.column(idx[k])))
}

/// The pose from control points in the camera frame `x` (12 values): the points in the camera
/// frame, in front of it, aligned with the world points (Kabsch).
fn pose_from_control(
    sys: &EpnpSystem,
    world: &[Vector3<f64>],
    x: &SVector<f64, 12>,
) -> Option<Pose> {
    let cc: [Vector3<f64>; 4] =
        std::array::from_fn(|j| Vector3::new(x[3 * j], x[3 * j + 1], x[3 * j + 2]));
    let mut cam: Vec<Vector3<f64>> = sys
        .alphas
        .iter()
        .map(|a| cc[0] * a[0] + cc[1] * a[1] + cc[2] * a[2] + cc[3] * a[3])
        .collect();
    if cam.iter().filter(|p| p[2] < 0.0).count() * 2 > world.len() {
        for p in &mut cam {
            *p = -*p;
        }
    }
    kabsch(world, &cam)
}

/// The six pairs of EPnP's four control points.
const PAIRS: [(usize, usize); 6] = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)];

/// EPnP's N = 1 solution alone, its null vector found by inverse iteration (a few 12×12
/// triangular solves instead of a full eigen-decomposition): the fast start for a
/// non-coplanar target. `None` if the iteration does not settle.
pub fn epnp_n1(world: &[Vector3<f64>], normalised: &[Vector2<f64>]) -> Option<Pose> {
    let sys = epnp_system(world, normalised).ok()?;
    let shift = sys.mtm.trace() * 1e-12 + 1e-300;
    let chol = (sys.mtm + SMatrix::<f64, 12, 12>::identity() * shift).cholesky()?;
    let mut v = SVector::<f64, 12>::from_element(1.0).normalize();
    for _ in 0..3 {
        let w = chol.solve(&v);
        let norm = w.norm();
        if !norm.is_finite() || norm == 0.0 {
            return None;
        }
        v = w / norm;
    }
    // Scale from the control points' distances.
    let (mut num, mut den) = (0.0, 0.0);
    for (a, b) in PAIRS {
        let dv = Vector3::new(
            v[3 * a] - v[3 * b],
            v[3 * a + 1] - v[3 * b + 1],
            v[3 * a + 2] - v[3 * b + 2],
        );
        num += dv.norm() * (sys.ctrl[a] - sys.ctrl[b]).norm();
        den += dv.norm_squared();
    }
    if den <= 0.0 {
        return None;
    }
    pose_from_control(&sys, world, &(v * (num / den)))
}

/// EPnP on normalised undistorted image points `n_i` of world points `p_i` (≥ 4, not all
/// collinear); the best of its N = 1, 2, 3 solutions by reprojection error.
pub fn epnp(world: &[Vector3<f64>], normalised: &[Vector2<f64>]) -> Result<Pose, PnpError> {
    let sys = epnp_system(world, normalised)?;
    let (ctrl, mtm) = (&sys.ctrl, sys.mtm);
    let v = smallest_four(&mtm).ok_or(PnpError::Degenerate)?;
    // L (6 × 10) and ρ of the control points' distances.
    let mut l = SMatrix::<f64, 6, 10>::zeros();
    let mut rho = SVector::<f64, 6>::zeros();
    for (row, &(a, b)) in PAIRS.iter().enumerate() {
        let dv: [Vector3<f64>; 4] = std::array::from_fn(|k| {
            Vector3::new(
                v[k][3 * a] - v[k][3 * b],
                v[k][3 * a + 1] - v[k][3 * b + 1],
                v[k][3 * a + 2] - v[k][3 * b + 2],
            )
        });
        let d = |i: usize, j: usize| dv[i].dot(&dv[j]);
        // [B11 B12 B22 B13 B23 B33 B14 B24 B34 B44]
        let vals = [
            d(0, 0),
            2.0 * d(0, 1),
            d(1, 1),
            2.0 * d(0, 2),
            2.0 * d(1, 2),
            d(2, 2),
            2.0 * d(0, 3),
            2.0 * d(1, 3),
            2.0 * d(2, 3),
            d(3, 3),
        ];
        for (c, x) in vals.iter().enumerate() {
            l[(row, c)] = *x;
        }
        rho[row] = (ctrl[a] - ctrl[b]).norm_squared();
    }
    // Least squares on a few columns of L, by the normal equations (at most 5 unknowns).
    let solve_cols = |cols: &[usize]| -> Option<Vec<f64>> {
        let k = cols.len();
        let mut ata = SMatrix::<f64, 5, 5>::identity();
        let mut atb = SVector::<f64, 5>::zeros();
        for i in 0..k {
            for j in 0..k {
                ata[(i, j)] = (0..6).map(|r| l[(r, cols[i])] * l[(r, cols[j])]).sum();
            }
            atb[i] = (0..6).map(|r| l[(r, cols[i])] * rho[r]).sum();
        }
        let x = ata.cholesky()?.solve(&atb);
        Some(x.iter().take(k).copied().collect())
    };
    let mut candidates: Vec<[f64; 4]> = Vec::new();
    if let Some(b) = solve_cols(&[0, 1, 3, 6]) {
        let b1 = b[0].abs().sqrt();
        if b1 > 0.0 {
            let s = if b[0] < 0.0 { -1.0 } else { 1.0 };
            candidates.push([b1, s * b[1] / b1, s * b[2] / b1, s * b[3] / b1]);
        }
    }
    if let Some(b) = solve_cols(&[0, 1, 2]) {
        let (mut b1, b2) = (b[0].abs().sqrt(), b[2].abs().sqrt());
        if b[1] < 0.0 {
            b1 = -b1;
        }
        candidates.push([b1, b2, 0.0, 0.0]);
    }
    if let Some(b) = solve_cols(&[0, 1, 2, 3, 4]) {
        let (mut b1, b2) = (b[0].abs().sqrt(), b[2].abs().sqrt());
        if b[1] < 0.0 {
            b1 = -b1;
        }
        let b3 = if b1.abs() > 1e-12 { b[3] / b1 } else { 0.0 };
        candidates.push([b1, b2, b3, 0.0]);
    }
    let mut best: Option<(f64, Pose)> = None;
    for mut beta in candidates {
        // Gauss–Newton on the four betas.
        for _ in 0..5 {
            let [b1, b2, b3, b4] = beta;
            let b10 = [
                b1 * b1,
                b1 * b2,
                b2 * b2,
                b1 * b3,
                b2 * b3,
                b3 * b3,
                b1 * b4,
                b2 * b4,
                b3 * b4,
                b4 * b4,
            ];
            let mut j = SMatrix::<f64, 6, 4>::zeros();
            let mut r = SVector::<f64, 6>::zeros();
            for row in 0..6 {
                let q = |c: usize| l[(row, c)];
                j[(row, 0)] = 2.0 * q(0) * b1 + q(1) * b2 + q(3) * b3 + q(6) * b4;
                j[(row, 1)] = q(1) * b1 + 2.0 * q(2) * b2 + q(4) * b3 + q(7) * b4;
                j[(row, 2)] = q(3) * b1 + q(4) * b2 + 2.0 * q(5) * b3 + q(8) * b4;
                j[(row, 3)] = q(6) * b1 + q(7) * b2 + q(8) * b3 + 2.0 * q(9) * b4;
                r[row] = rho[row] - (0..10).map(|c| q(c) * b10[c]).sum::<f64>();
            }
            let Some(step) = (j.transpose() * j)
                .try_inverse()
                .map(|m| m * j.transpose() * r)
            else {
                break;
            };
            for k in 0..4 {
                beta[k] += step[k];
            }
        }
        let x: SVector<f64, 12> = v[0] * beta[0] + v[1] * beta[1] + v[2] * beta[2] + v[3] * beta[3];
        let Some(pose) = pose_from_control(&sys, world, &x) else {
            continue;
        };
        let err: f64 = world
            .iter()
            .zip(normalised)
            .map(|(p, q)| {
                let c = pose.to_camera(p);
                if c[2] <= 0.0 {
                    1e6
                } else {
                    (Vector2::new(c[0] / c[2], c[1] / c[2]) - q).norm_squared()
                }
            })
            .sum();
        if err.is_finite() && best.as_ref().is_none_or(|(e, _)| err < *e) {
            best = Some((err, pose));
        }
        // A candidate that already fits to 1e-4 (0.4 px at f = 3826 px) is good enough to
        // start the refinement: the others are not tried.
        if (err / world.len() as f64).sqrt() < 1e-4 {
            break;
        }
    }
    best.map(|b| b.1).ok_or(PnpError::Degenerate)
}

/// Residuals and Jacobian of the reprojection at `pose`: `None` if a point is behind.
fn linearise(
    camera: &Camera,
    world: &[Vector3<f64>],
    pixels: &[Vector2<f64>],
    pose: &Pose,
) -> Option<(f64, Matrix6<f64>, Vector6<f64>)> {
    let mut jtj = Matrix6::zeros();
    let mut jtr = Vector6::zeros();
    let mut ss = 0.0;
    let r = pose.r.matrix();
    for (p, px) in world.iter().zip(pixels) {
        let rp = r * p;
        let c = rp + pose.t;
        let (proj, jp) = camera.project_with_jacobian(&c)?;
        let res = proj - px;
        ss += res.norm_squared();
        // J = jp · [−[R p]×, I]: the rotation columns are jp's rows crossed with R p.
        for row in 0..2 {
            let a = Vector3::new(jp[(row, 0)], jp[(row, 1)], jp[(row, 2)]);
            let w = rp.cross(&a);
            let j = [w[0], w[1], w[2], a[0], a[1], a[2]];
            for i in 0..6 {
                jtr[i] += j[i] * res[row];
                for k in i..6 {
                    jtj[(i, k)] += j[i] * j[k];
                }
            }
        }
    }
    for i in 0..6 {
        for k in 0..i {
            jtj[(i, k)] = jtj[(k, i)];
        }
    }
    Some((ss, jtj, jtr))
}

/// The smallest blob-centre noise the covariance assumes, px. σ comes from the residuals, but
/// with few LEDs (6 LEDs leave 6 degrees of freedom) they can say much less than the truth;
/// the detector's measured centre noise on rendered frames is 0.0075 px RMS.
pub const MIN_CENTRE_SD_PX: f64 = 0.01;

/// Levenberg–Marquardt on the pixel reprojection error from `start`.
pub fn refine(
    camera: &Camera,
    world: &[Vector3<f64>],
    pixels: &[Vector2<f64>],
    start: Pose,
) -> Result<PoseSolution, PnpError> {
    let n = world.len();
    if n < 4 {
        return Err(PnpError::TooFew(n, 4));
    }
    let mut pose = start;
    let (mut ss, mut jtj, mut jtr) = linearise(camera, world, pixels, &pose)
        .ok_or(PnpError::NoConvergence("behind the camera"))?;
    let mut lambda = 1e-3;
    let mut iterations = 0;
    for _ in 0..50 {
        iterations += 1;
        let mut a = jtj;
        for k in 0..6 {
            a[(k, k)] *= 1.0 + lambda;
        }
        let Some(step) = a.cholesky().map(|c| c.solve(&(-jtr))) else {
            lambda *= 10.0;
            continue;
        };
        // At the minimum the step vanishes (1e-11 rad or m: far below any noise).
        if step.norm() < 1e-11 {
            break;
        }
        // X_c = exp(ω)·R·X + t + δt: the rotation perturbed on the left, t shifted.
        let trial = Pose {
            r: Rotation3::new(Vector3::new(step[0], step[1], step[2])) * pose.r,
            t: pose.t + Vector3::new(step[3], step[4], step[5]),
        };
        let next = linearise(camera, world, pixels, &trial);
        match next {
            Some((s2, j2, r2)) if s2 < ss => {
                let done = (ss - s2) <= 1e-10 * ss || step.norm() < 1e-12;
                pose = trial;
                (ss, jtj, jtr) = (s2, j2, r2);
                lambda = (lambda * 0.3).max(1e-9);
                if done {
                    break;
                }
            }
            _ => {
                // No decrease. A tiny step that does not lower the cost (by more than rounding)
                // means the minimum is reached; otherwise the step was too long: damp.
                let flat = next.is_some_and(|(s2, _, _)| s2 - ss <= 1e-10 * ss);
                if step.norm() < 1e-8 || flat {
                    break;
                }
                lambda = lambda.max(1e-4) * 10.0;
                if lambda > 1e4 {
                    break;
                }
            }
        }
    }
    let dof = (2 * n).saturating_sub(6).max(1) as f64;
    let sigma2 = (ss / dof).max(MIN_CENTRE_SD_PX * MIN_CENTRE_SD_PX);
    let cov = jtj.try_inverse().ok_or(PnpError::Degenerate)? * sigma2;
    Ok(PoseSolution {
        pose,
        rms_px: (ss / n as f64).sqrt(),
        cov,
        iterations,
    })
}

/// EPnP on the undistorted pixels, then [`refine`].
pub fn solve_pnp(
    camera: &Camera,
    world: &[Vector3<f64>],
    pixels: &[Vector2<f64>],
) -> Result<PoseSolution, PnpError> {
    solve_pnp_from(camera, world, pixels, None)
}

/// [`solve_pnp`] that first refines from `start` (a prediction, or the pose of the last
/// refinement) and needs no EPnP when that fits.
pub fn solve_pnp_from(
    camera: &Camera,
    world: &[Vector3<f64>],
    pixels: &[Vector2<f64>],
    start: Option<&Pose>,
) -> Result<PoseSolution, PnpError> {
    if world.len() < 6 || pixels.len() != world.len() {
        return Err(PnpError::TooFew(world.len().min(pixels.len()), 6));
    }
    let normalised = pixels
        .iter()
        .enumerate()
        .map(|(i, p)| {
            if !(p[0].is_finite() && p[1].is_finite()) {
                return Err(PnpError::BadPixel(i));
            }
            camera.undistort(p).ok_or(PnpError::BadPixel(i))
        })
        .collect::<Result<Vec<_>, _>>()?;
    // The given start, then the fast N = 1 start; the full EPnP if neither fits (a
    // near-planar view, say).
    let fast = std::iter::once_with(|| epnp_n1(world, &normalised)).flatten();
    for s in start.copied().into_iter().chain(fast) {
        if let Ok(s) = refine(camera, world, pixels, s) {
            if s.rms_px <= FAST_START_RMS_PX {
                return Ok(s);
            }
        }
    }
    let start = epnp(world, &normalised)?;
    refine(camera, world, pixels, start)
}

/// A refinement from a start (given, or EPnP's N = 1) that fits this well is taken (a wrong
/// local minimum fits pixels, not hundredths of them).
const FAST_START_RMS_PX: f64 = 0.5;

/// The Cramér–Rao bound of the pose parameters `[δθ, δt]` (as [`PoseSolution::cov`]) for
/// `world` points seen from `pose` with independent Gaussian centre noise of `sigma_px` per
/// axis: `σ²(JᵀJ)⁻¹` at the truth. `None` if a point is behind the camera or the geometry is
/// degenerate.
pub fn cramer_rao(
    camera: &Camera,
    world: &[Vector3<f64>],
    pose: &Pose,
    sigma_px: f64,
) -> Option<Matrix6<f64>> {
    let pixels: Vec<Vector2<f64>> = world
        .iter()
        .map(|p| camera.project(&pose.to_camera(p)))
        .collect::<Option<_>>()?;
    let (_, jtj, _) = linearise(camera, world, &pixels, pose)?;
    Some(jtj.try_inverse()? * sigma_px * sigma_px)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::target::Target;

    fn view(d: f64, yaw_off: f64) -> Pose {
        // The camera d metres in front of the reference target, looking back at it.
        let centre = Vector3::new(d * yaw_off.cos(), d * yaw_off.sin(), 0.05);
        Pose::looking(centre, yaw_off + std::f64::consts::PI, 0.0, 0.02)
    }

    fn pixels(camera: &Camera, pose: &Pose, world: &[Vector3<f64>]) -> Vec<Vector2<f64>> {
        world
            .iter()
            .map(|p| camera.project(&pose.to_camera(p)).unwrap())
            .collect()
    }

    #[test]
    fn looking_builds_the_pose_it_says() {
        let p = Pose::looking(Vector3::new(6.0, 1.0, 0.2), 3.0, 0.0, 0.0);
        assert!((p.camera_centre() - Vector3::new(6.0, 1.0, 0.2)).norm() < 1e-12);
        assert!((p.optical_axis_yaw() - 3.0).abs() < 1e-12);
        // The world's up is the image's up (−y of the camera).
        let up = p.r * Vector3::z();
        assert!((up - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12, "{up}");
    }

    #[test]
    fn exact_points_give_the_exact_pose_with_and_without_distortion() {
        let t = Target::default();
        let world: Vec<_> = t.leds.iter().map(|l| l.position_m).collect();
        for camera in [
            Camera::default(),
            Camera {
                distortion: [-0.1, 0.05, 0.0005, -0.0003, 0.0],
                ..Camera::default()
            },
        ] {
            for (d, a) in [(3.5, 0.0), (6.0, 0.5), (10.0, -0.7)] {
                let truth = view(d, a);
                let px = pixels(&camera, &truth, &world);
                let s = solve_pnp(&camera, &world, &px).unwrap();
                assert!(s.rms_px < 1e-6, "{d} m {a} rad: {}", s.rms_px);
                assert!((s.pose.camera_centre() - truth.camera_centre()).norm() < 1e-7);
                let e = epnp(
                    &world,
                    &px.iter()
                        .map(|p| camera.undistort(p).unwrap())
                        .collect::<Vec<_>>(),
                )
                .unwrap();
                assert!((e.camera_centre() - truth.camera_centre()).norm() < 1e-6);
            }
        }
    }

    /// Monte Carlo RMSE of the rotation and translation against the Cramér–Rao bound, for
    /// `trials` draws of Gaussian centre noise.
    pub(crate) fn efficiency(
        camera: &Camera,
        truth: &Pose,
        sigma: f64,
        trials: usize,
        seed: u64,
    ) -> (f64, f64) {
        let t = Target::default();
        let world: Vec<_> = t.leds.iter().map(|l| l.position_m).collect();
        let clean = pixels(camera, truth, &world);
        let crb = cramer_rao(camera, &world, truth, sigma).unwrap();
        // A small deterministic Gaussian generator (Box–Muller on an LCG): no dev-dependency.
        let mut state = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let mut uniform = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let mut gauss =
            || (-2.0 * uniform().ln()).sqrt() * (std::f64::consts::TAU * uniform()).cos();
        let (mut er, mut et) = (0.0, 0.0);
        for _ in 0..trials {
            let noisy: Vec<_> = clean
                .iter()
                .map(|p| p + Vector2::new(gauss(), gauss()) * sigma)
                .collect();
            let s = solve_pnp(camera, &world, &noisy).unwrap();
            let dr = (s.pose.r * truth.r.inverse()).scaled_axis();
            er += dr.norm_squared();
            et += (s.pose.t - truth.t).norm_squared();
        }
        let n = trials as f64;
        let bound_r = (crb[(0, 0)] + crb[(1, 1)] + crb[(2, 2)]).sqrt();
        let bound_t = (crb[(3, 3)] + crb[(4, 4)] + crb[(5, 5)]).sqrt();
        ((er / n).sqrt() / bound_r, (et / n).sqrt() / bound_t)
    }

    #[test]
    fn the_pose_is_statistically_efficient() {
        // RMSE within 5 % of the Cramér–Rao bound (2000 trials: the RMSE itself is known to
        // about ±1.6 %), near, oblique and far, 0.02 px centre noise.
        let camera = Camera::default();
        for (k, (d, a)) in [(3.5, 0.0), (6.0, 0.7), (10.0, -0.3)]
            .into_iter()
            .enumerate()
        {
            let (r, t) = efficiency(&camera, &view(d, a), 0.02, 2000, k as u64 + 1);
            eprintln!("{d} m, {a} rad: RMSE/bound rotation {r:.4}, translation {t:.4}");
            assert!(
                r <= 1.05 && t <= 1.05 && r > 0.9 && t > 0.9,
                "{d} m: rotation {r:.3}, translation {t:.3} × bound"
            );
        }
    }

    #[test]
    fn degenerate_and_short_input_is_refused() {
        let c = Camera::default();
        let line: Vec<_> = (0..8)
            .map(|k| Vector3::new(0.0, k as f64 * 0.05, 0.0))
            .collect();
        let px: Vec<_> = (0..8)
            .map(|k| Vector2::new(1000.0 + k as f64 * 30.0, 1000.0))
            .collect();
        assert_eq!(solve_pnp(&c, &line, &px).unwrap_err(), PnpError::Degenerate);
        assert_eq!(
            solve_pnp(&c, &line[..5], &px[..5]).unwrap_err(),
            PnpError::TooFew(5, 6)
        );
        let t = Target::default();
        let world: Vec<_> = t.leds.iter().map(|l| l.position_m).collect();
        let mut px = pixels(&c, &view(6.0, 0.0), &world);
        px[3][0] = f64::NAN;
        assert_eq!(
            solve_pnp(&c, &world, &px).unwrap_err(),
            PnpError::BadPixel(3)
        );
    }
}
