//! VLPO, the paper's vision localization pre-optimisation (§2.4.1), in the well-posed form of
//! docs/design.md §3.9: over a sliding window of the last k vision frames, find the poses `p_i` that
//! minimise
//!
//! ```text
//! Σ‖S_i^{-1/2}(p_i − p_i^vision)‖² + Σ‖Ω_i^{-1/2}(R_iᵀ(t_{i+1} − t_i), θ_{i+1} − θ_i) − p̂_i)‖²
//! ```
//!
//! (vision priors, and the odometry/IMU motion `p̂_i` between frames i and i+1 expressed in
//! frame i). Eq. 12 of the paper alone has no absolute term and is rank-deficient; the vision
//! priors make the problem well posed. Gauss–Newton on the normal equations, whose matrix is
//! block tridiagonal (3×3 blocks): factorised by faer's sparse Cholesky, the symbolic analysis
//! done once per window length. Steps are limited, and iteration stops when a step is below the
//! tolerance.

use crate::sr_cdkf::wrap;
use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Mat, Side};
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

/// One frame of the window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// The vision pose `[x, y, θ]` (m, m, rad).
    pub vision: Vector3<f64>,
    /// Its covariance `S_i`.
    pub vision_cov: Matrix3<f64>,
    /// The motion from this frame to the next, in this frame: `[Δx, Δy, Δθ]` (ignored for the
    /// last frame).
    pub motion: Vector3<f64>,
    /// Its covariance `Ω_i`.
    pub motion_cov: Matrix3<f64>,
}

/// Settings of the optimiser.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VlpoConfig {
    /// Gauss–Newton iterations at most.
    pub max_iterations: usize,
    /// A step whose largest component is below this (m or rad) ends the iteration.
    pub tolerance: f64,
    /// Largest position change of one pose in one step, m (larger steps are scaled down).
    pub max_step_m: f64,
    /// Largest angle change of one pose in one step, rad.
    pub max_step_rad: f64,
}

impl Default for VlpoConfig {
    fn default() -> Self {
        Self {
            max_iterations: 10,
            tolerance: 1e-9,
            max_step_m: 0.5,
            max_step_rad: 0.2,
        }
    }
}

/// The optimised window.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// The optimised poses, oldest first.
    pub poses: Vec<Vector3<f64>>,
    /// Covariance of the newest pose (the 3×3 block of the inverse normal matrix).
    pub newest_cov: Matrix3<f64>,
    /// Iterations made.
    pub iterations: usize,
    /// Whether the last step was below the tolerance.
    pub converged: bool,
    /// The cost at the start and at the end.
    pub cost: (f64, f64),
}

/// Why the window could not be solved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VlpoError {
    /// No frames.
    #[error("the window is empty")]
    Empty,
    /// A covariance is not positive definite (or holds NaN).
    #[error("frame {0}: a covariance is not positive definite")]
    Covariance(usize),
    /// The normal matrix could not be factorised.
    #[error("the normal equations could not be factorised: {0}")]
    Factorisation(String),
}

fn rot(th: f64) -> Matrix2<f64> {
    let (s, c) = th.sin_cos();
    Matrix2::new(c, -s, s, c)
}

/// The odometry residual between poses `a` and `b` with measured motion `m`, and its Jacobians
/// with respect to `a` and `b`.
fn motion_residual(
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    m: &Vector3<f64>,
) -> (Vector3<f64>, Matrix3<f64>, Matrix3<f64>) {
    let rt = rot(a[2]).transpose();
    let d = Vector2::new(b[0] - a[0], b[1] - a[1]);
    let local = rt * d;
    let r = Vector3::new(local[0] - m[0], local[1] - m[1], wrap(b[2] - a[2] - m[2]));
    let (s, c) = a[2].sin_cos();
    // d(Rᵀd)/dθ = [−s·dx + c·dy, −c·dx − s·dy]
    let dth = Vector2::new(-s * d[0] + c * d[1], -c * d[0] - s * d[1]);
    let mut ja = Matrix3::zeros();
    ja.fixed_view_mut::<2, 2>(0, 0).copy_from(&(-rt));
    ja.fixed_view_mut::<2, 1>(0, 2).copy_from(&dth);
    ja[(2, 2)] = -1.0;
    let mut jb = Matrix3::zeros();
    jb.fixed_view_mut::<2, 2>(0, 0).copy_from(&rt);
    jb[(2, 2)] = 1.0;
    (r, ja, jb)
}

fn vision_residual(p: &Vector3<f64>, v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(p[0] - v[0], p[1] - v[1], wrap(p[2] - v[2]))
}

/// The sliding-window optimiser. Keeps the symbolic factorisation of the last window length.
#[derive(Debug, Default)]
pub struct Vlpo {
    config: VlpoConfig,
    symbolic: Option<(usize, SymbolicLlt<usize>)>,
}

/// Normal equations, block tridiagonal: diagonal blocks and the blocks below the diagonal.
struct Normal {
    diag: Vec<Matrix3<f64>>,
    below: Vec<Matrix3<f64>>,
    g: Vec<Vector3<f64>>,
    cost: f64,
}

impl Vlpo {
    /// An optimiser with `config`.
    pub fn new(config: VlpoConfig) -> Self {
        Self {
            config,
            symbolic: None,
        }
    }

    fn normal(
        frames: &[Frame],
        info: &[(Matrix3<f64>, Matrix3<f64>)],
        poses: &[Vector3<f64>],
    ) -> Normal {
        let k = frames.len();
        let mut n = Normal {
            diag: vec![Matrix3::zeros(); k],
            below: vec![Matrix3::zeros(); k.saturating_sub(1)],
            g: vec![Vector3::zeros(); k],
            cost: 0.0,
        };
        for i in 0..k {
            let (lv, lo) = &info[i];
            let r = vision_residual(&poses[i], &frames[i].vision);
            n.diag[i] += lv;
            n.g[i] += lv * r;
            n.cost += (r.transpose() * lv * r)[(0, 0)];
            if i + 1 < k {
                let (r, ja, jb) = motion_residual(&poses[i], &poses[i + 1], &frames[i].motion);
                n.diag[i] += ja.transpose() * lo * ja;
                n.diag[i + 1] += jb.transpose() * lo * jb;
                n.below[i] += jb.transpose() * lo * ja;
                n.g[i] += ja.transpose() * lo * r;
                n.g[i + 1] += jb.transpose() * lo * r;
                n.cost += (r.transpose() * lo * r)[(0, 0)];
            }
        }
        n
    }

    fn factorise(&mut self, n: &Normal) -> Result<Llt<usize, f64>, VlpoError> {
        let k = n.diag.len();
        let mut t = Vec::with_capacity(9 * (2 * k));
        for i in 0..k {
            for r in 0..3 {
                for c in 0..=r {
                    t.push(Triplet::new(3 * i + r, 3 * i + c, n.diag[i][(r, c)]));
                }
            }
            if i + 1 < k {
                for r in 0..3 {
                    for c in 0..3 {
                        t.push(Triplet::new(3 * (i + 1) + r, 3 * i + c, n.below[i][(r, c)]));
                    }
                }
            }
        }
        let m = SparseColMat::<usize, f64>::try_new_from_triplets(3 * k, 3 * k, &t)
            .map_err(|e| VlpoError::Factorisation(format!("{e:?}")))?;
        let symbolic = match &self.symbolic {
            Some((len, s)) if *len == k => s.clone(),
            _ => {
                let s = SymbolicLlt::try_new(m.symbolic(), Side::Lower)
                    .map_err(|e| VlpoError::Factorisation(format!("{e:?}")))?;
                self.symbolic = Some((k, s.clone()));
                s
            }
        };
        Llt::try_new_with_symbolic(symbolic, m.as_ref(), Side::Lower)
            .map_err(|e| VlpoError::Factorisation(format!("{e:?}")))
    }

    /// Optimises the window, starting from the vision poses.
    pub fn solve(&mut self, frames: &[Frame]) -> Result<Solution, VlpoError> {
        let k = frames.len();
        if k == 0 {
            return Err(VlpoError::Empty);
        }
        let mut info = Vec::with_capacity(k);
        for (i, f) in frames.iter().enumerate() {
            let lv = f
                .vision_cov
                .try_inverse()
                .filter(|m| m.cholesky().is_some());
            let lo = if i + 1 < k {
                f.motion_cov
                    .try_inverse()
                    .filter(|m| m.cholesky().is_some())
            } else {
                Some(Matrix3::zeros())
            };
            match (lv, lo) {
                (Some(a), Some(b)) => info.push((a, b)),
                _ => return Err(VlpoError::Covariance(i)),
            }
        }
        let mut poses: Vec<Vector3<f64>> = frames.iter().map(|f| f.vision).collect();
        let mut n = Self::normal(frames, &info, &poses);
        let cost0 = n.cost;
        let mut iterations = 0;
        let mut converged = false;
        while iterations < self.config.max_iterations {
            iterations += 1;
            let llt = self.factorise(&n)?;
            let mut rhs = Mat::<f64>::from_fn(3 * k, 1, |r, _| -n.g[r / 3][r % 3]);
            llt.solve_in_place(rhs.as_mut());
            // Step limit: scale the whole step so that no pose moves too far.
            let mut scale: f64 = 1.0;
            let mut largest: f64 = 0.0;
            for i in 0..k {
                let dp = rhs[(3 * i, 0)].hypot(rhs[(3 * i + 1, 0)]);
                let da = rhs[(3 * i + 2, 0)].abs();
                largest = largest.max(dp).max(da);
                if dp > self.config.max_step_m {
                    scale = scale.min(self.config.max_step_m / dp);
                }
                if da > self.config.max_step_rad {
                    scale = scale.min(self.config.max_step_rad / da);
                }
            }
            if !largest.is_finite() {
                return Err(VlpoError::Factorisation(
                    "the step is not finite".to_owned(),
                ));
            }
            for (i, p) in poses.iter_mut().enumerate() {
                p[0] += scale * rhs[(3 * i, 0)];
                p[1] += scale * rhs[(3 * i + 1, 0)];
                p[2] = wrap(p[2] + scale * rhs[(3 * i + 2, 0)]);
            }
            n = Self::normal(frames, &info, &poses);
            if largest * scale < self.config.tolerance {
                converged = true;
                break;
            }
        }
        // Covariance of the newest pose: solve H·X = E for the last three unit columns.
        let llt = self.factorise(&n)?;
        let mut e = Mat::<f64>::zeros(3 * k, 3);
        for c in 0..3 {
            e[(3 * (k - 1) + c, c)] = 1.0;
        }
        llt.solve_in_place(e.as_mut());
        let newest_cov = Matrix3::from_fn(|r, c| e[(3 * (k - 1) + r, c)]);
        Ok(Solution {
            poses,
            newest_cov,
            iterations,
            converged,
            cost: (cost0, n.cost),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gauss::Gauss;
    use nalgebra::{DMatrix, DVector};

    /// A window along a curve, the truth, and frames with noise of the given standard deviations.
    fn window(
        k: usize,
        g: &mut Gauss,
        vis_sd: f64,
        odo_sd: f64,
    ) -> (Vec<Vector3<f64>>, Vec<Frame>) {
        let truth: Vec<Vector3<f64>> = (0..k)
            .map(|i| {
                let t = i as f64 * 0.2;
                Vector3::new(5.0 + 0.4 * t, 2.0 + 0.1 * t * t, wrap(3.0 + 0.15 * t))
            })
            .collect();
        let frames = (0..k)
            .map(|i| {
                let motion = if i + 1 < k {
                    let (r, _, _) = motion_residual(&truth[i], &truth[i + 1], &Vector3::zeros());
                    r + Vector3::new(g.normal(), g.normal(), 0.1 * g.normal()) * odo_sd
                } else {
                    Vector3::zeros()
                };
                Frame {
                    vision: truth[i]
                        + Vector3::new(g.normal(), g.normal(), 0.001 * g.normal()) * vis_sd,
                    vision_cov: Matrix3::from_diagonal(&Vector3::new(
                        vis_sd * vis_sd,
                        vis_sd * vis_sd,
                        (0.001 * vis_sd).powi(2),
                    )),
                    motion,
                    motion_cov: Matrix3::from_diagonal(&Vector3::new(
                        odo_sd * odo_sd,
                        odo_sd * odo_sd,
                        (0.1 * odo_sd).powi(2),
                    )),
                }
            })
            .collect();
        (truth, frames)
    }

    /// The same Gauss–Newton problem with dense normal equations (nalgebra), as the reference.
    fn dense_reference(frames: &[Frame]) -> Vec<Vector3<f64>> {
        let k = frames.len();
        let mut poses: Vec<Vector3<f64>> = frames.iter().map(|f| f.vision).collect();
        for _ in 0..20 {
            let mut h = DMatrix::<f64>::zeros(3 * k, 3 * k);
            let mut g = DVector::<f64>::zeros(3 * k);
            for i in 0..k {
                let lv = frames[i].vision_cov.try_inverse().unwrap();
                let r = vision_residual(&poses[i], &frames[i].vision);
                h.fixed_view_mut::<3, 3>(3 * i, 3 * i).add_assign(&lv);
                g.fixed_rows_mut::<3>(3 * i).add_assign(&(lv * r));
                if i + 1 < k {
                    let lo = frames[i].motion_cov.try_inverse().unwrap();
                    let (r, ja, jb) = motion_residual(&poses[i], &poses[i + 1], &frames[i].motion);
                    let mut j = DMatrix::<f64>::zeros(3, 3 * k);
                    j.fixed_view_mut::<3, 3>(0, 3 * i).copy_from(&ja);
                    j.fixed_view_mut::<3, 3>(0, 3 * (i + 1)).copy_from(&jb);
                    let lo = DMatrix::from_column_slice(3, 3, lo.as_slice());
                    h += j.transpose() * &lo * &j;
                    g += j.transpose() * &lo * DVector::from_column_slice(r.as_slice());
                }
            }
            let d = h.cholesky().unwrap().solve(&(-g));
            for (i, p) in poses.iter_mut().enumerate() {
                *p += d.fixed_rows::<3>(3 * i);
                p[2] = wrap(p[2]);
            }
        }
        poses
    }

    use std::ops::AddAssign;

    #[test]
    fn the_sparse_solution_is_the_dense_one() {
        let mut g = Gauss(11);
        let (_, frames) = window(10, &mut g, 0.002, 0.001);
        let s = Vlpo::new(VlpoConfig::default()).solve(&frames).unwrap();
        assert!(s.converged && s.cost.1 <= s.cost.0);
        let reference = dense_reference(&frames);
        for (a, b) in s.poses.iter().zip(&reference) {
            assert!((a - b).norm() < 1e-10, "{a} vs {b}");
        }
    }

    /// Monte Carlo against the simulated truth: the optimised newest pose is closer to the
    /// truth than the newest vision pose, by about what the window's information predicts, and
    /// the reported covariance matches the observed error.
    #[test]
    fn the_window_improves_on_vision_and_knows_its_uncertainty() {
        let mut g = Gauss(5);
        let mut opt = Vlpo::new(VlpoConfig::default());
        let (mut e_vis, mut e_opt, mut predicted) = (0.0, 0.0, 0.0);
        let runs = 400;
        for _ in 0..runs {
            let (truth, frames) = window(10, &mut g, 0.002, 0.0005);
            let s = opt.solve(&frames).unwrap();
            let last = truth.len() - 1;
            e_vis += (frames[last].vision - truth[last])
                .fixed_rows::<2>(0)
                .norm_squared();
            e_opt += (s.poses[last] - truth[last])
                .fixed_rows::<2>(0)
                .norm_squared();
            predicted += s.newest_cov[(0, 0)] + s.newest_cov[(1, 1)];
        }
        let (rms_vis, rms_opt) = ((e_vis / runs as f64).sqrt(), (e_opt / runs as f64).sqrt());
        let rms_pred = (predicted / runs as f64).sqrt();
        eprintln!("vision {rms_vis:.6} m, optimised {rms_opt:.6} m, predicted {rms_pred:.6} m");
        assert!(
            rms_opt < 0.6 * rms_vis,
            "vision {rms_vis} m, optimised {rms_opt} m"
        );
        assert!(
            (rms_opt / rms_pred - 1.0).abs() < 0.15,
            "observed {rms_opt} m, predicted {rms_pred} m"
        );
    }

    #[test]
    fn bad_input_is_refused_clearly() {
        let mut g = Gauss(1);
        let (_, mut frames) = window(4, &mut g, 0.002, 0.001);
        assert_eq!(Vlpo::default().solve(&[]), Err(VlpoError::Empty));
        frames[2].vision_cov[(0, 0)] = -1.0;
        assert_eq!(
            Vlpo::default().solve(&frames),
            Err(VlpoError::Covariance(2))
        );
        frames[2].vision_cov[(0, 0)] = f64::NAN;
        assert_eq!(
            Vlpo::default().solve(&frames),
            Err(VlpoError::Covariance(2))
        );
    }

    #[test]
    fn a_single_frame_is_its_vision_pose() {
        let f = Frame {
            vision: Vector3::new(1.0, 2.0, 0.5),
            vision_cov: Matrix3::identity() * 1e-6,
            motion: Vector3::zeros(),
            motion_cov: Matrix3::identity(),
        };
        let s = Vlpo::default().solve(&[f]).unwrap();
        assert!((s.poses[0] - f.vision).norm() < 1e-12);
        assert!((s.newest_cov - f.vision_cov).norm() < 1e-15);
    }
}
