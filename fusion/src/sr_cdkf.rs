//! The square-root central difference Kalman filter (SR-CDKF; Nørgaard, Poulsen & Ravn 2000)
//! as the paper's §2.4.2 uses it (Eq. 17–25), generic over the sizes of state, noise and
//! measurement, with angles wrapped in every sigma-point mean and residual.
//!
//! Reading of the paper, made precise (docs/design.md §3.10):
//! - Eq. 20d and 23d, `qr{S_c1 + S_c2}`, are the triangular factor of the two blocks side by
//!   side, `qr{[S_c1 S_c2]}`, as in Nørgaard's derivation (a sum would not be a covariance
//!   square root).
//! - Eq. 24a's weight is √W^c1 = 1/(2h) on the unscaled differences (Nørgaard's
//!   `P_xy = S_x S_yx⁽¹⁾ᵀ`); with W^c1 itself the cross-covariance would be 1/(2h) ≈ 3.5 times
//!   too small. The tests show the filter equal to the exact Kalman filter on a linear model.
//! - Eq. 25b's `cholupdate` downdate is done as one QR of `[S⁻ − K·S_yx⁽¹⁾, K·S_yn⁽¹⁾, K·S_y⁽²⁾]`:
//!   the same factor, never a failed downdate.
//!
//! The process and measurement noise enter through augmented sigma points (Eq. 19, 22), so
//! models may use them non-additively.

use nalgebra::{SMatrix, SVector};

/// h = √3, the optimal interval for Gaussian priors (Eq. 19).
pub const H: f64 = 1.732_050_807_568_877_2;

/// Wraps an angle into (−π, π].
pub fn wrap(a: f64) -> f64 {
    let w = (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    if w == -std::f64::consts::PI {
        std::f64::consts::PI
    } else {
        w
    }
}

/// The filter cannot go on: its covariance or innovation covariance lost definiteness, or a
/// model returned NaN/∞. The state is left as it was before the step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FilterError {
    /// A model produced a non-finite value.
    #[error("{0} model returned a NaN or infinite value")]
    NotFinite(&'static str),
    /// A square-root factor has a zero (or NaN) on its diagonal.
    #[error("{0} covariance is not positive definite")]
    NotPositiveDefinite(&'static str),
}

/// Triangularises: the lower-triangular `S` (N×N) with `S·Sᵀ = A·Aᵀ` for `A` = the first `k`
/// columns of `a` (N×K), by Householder reflections on the rows of `A` (the QR of `Aᵀ`).
/// Signs are normalised so that the diagonal is non-negative.
fn tria<const N: usize, const K: usize>(a: &SMatrix<f64, N, K>, k: usize) -> SMatrix<f64, N, N> {
    // Work on the rows of A: an LQ factorisation A = L·Q, so A·Aᵀ = L·Lᵀ.
    let mut w = *a;
    let k = k.min(K);
    for i in 0..N.min(k) {
        // Householder on row i, columns i..k.
        let mut norm2 = 0.0;
        for j in i..k {
            norm2 += w[(i, j)] * w[(i, j)];
        }
        let norm = norm2.sqrt();
        if norm == 0.0 {
            continue;
        }
        let alpha = if w[(i, i)] > 0.0 { -norm } else { norm };
        let v0 = w[(i, i)] - alpha;
        // v = [v0, w[i, i+1..k]]; beta = 2 / vᵀv
        let vtv = v0 * v0 + (norm2 - w[(i, i)] * w[(i, i)]);
        if vtv == 0.0 {
            continue;
        }
        let beta = 2.0 / vtv;
        for r in i..N {
            let mut dot = w[(r, i)] * v0;
            for j in i + 1..k {
                dot += w[(r, j)] * w[(i, j)];
            }
            let f = beta * dot;
            // Row i's own tail holds v until the last update of row i.
            if r == i {
                continue;
            }
            w[(r, i)] -= f * v0;
            for j in i + 1..k {
                let vij = w[(i, j)];
                w[(r, j)] -= f * vij;
            }
        }
        w[(i, i)] = alpha;
        for j in i + 1..k {
            w[(i, j)] = 0.0;
        }
    }
    let mut s = SMatrix::<f64, N, N>::zeros();
    for c in 0..N.min(k) {
        let sign = if w[(c, c)] < 0.0 { -1.0 } else { 1.0 };
        for r in c..N {
            s[(r, c)] = sign * w[(r, c)];
        }
    }
    s
}

/// The square-root factor of the spread `[c1 c2]` (Eq. 20d, 23d). `A2` must be `2·A`.
fn spread<const D: usize, const A: usize, const A2: usize>(
    c1: &SMatrix<f64, D, A>,
    c2: &SMatrix<f64, D, A>,
) -> SMatrix<f64, D, D> {
    let mut stack = SMatrix::<f64, D, A2>::zeros();
    for j in 0..A {
        stack.set_column(j, &c1.column(j));
        stack.set_column(A + j, &c2.column(j));
    }
    tria(&stack, A2)
}

/// Whether every diagonal entry of a triangular factor is positive (NaN is not).
fn positive_diagonal<const D: usize>(s: &SMatrix<f64, D, D>) -> bool {
    (0..D).all(|i| s[(i, i)] > 0.0)
}

/// The differences of angle components are wrapped; `mask[i]` says which are angles.
fn diff<const D: usize>(
    a: &SVector<f64, D>,
    b: &SVector<f64, D>,
    mask: &[bool; D],
) -> SVector<f64, D> {
    let mut d = a - b;
    for i in 0..D {
        if mask[i] {
            d[i] = wrap(d[i]);
        }
    }
    d
}

/// The state of an SR-CDKF: mean and lower-triangular square root of the covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SrCdkf<const N: usize> {
    /// State mean.
    pub x: SVector<f64, N>,
    /// Lower-triangular `S` with covariance `P = S·Sᵀ`.
    pub s: SMatrix<f64, N, N>,
    /// Which state components are angles (wrapped into (−π, π]).
    pub angles: [bool; N],
}

/// What a measurement update saw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Innovation<const M: usize> {
    /// Measurement minus prediction (angles wrapped).
    pub residual: SVector<f64, M>,
    /// Squared Mahalanobis distance of the residual.
    pub mahalanobis2: f64,
    /// Whether the update was applied (false: rejected by the gate).
    pub applied: bool,
}

impl<const N: usize> SrCdkf<N> {
    /// A filter at `x` with covariance square root `s` (Eq. 18; `s` = chol(P₀)).
    pub fn new(x: SVector<f64, N>, s: SMatrix<f64, N, N>, angles: [bool; N]) -> Self {
        let mut f = Self { x, s, angles };
        f.wrap_state();
        f
    }

    fn wrap_state(&mut self) {
        for i in 0..N {
            if self.angles[i] {
                self.x[i] = wrap(self.x[i]);
            }
        }
    }

    /// The covariance `S·Sᵀ`.
    pub fn covariance(&self) -> SMatrix<f64, N, N> {
        self.s * self.s.transpose()
    }

    /// The images under `g` of the augmented sigma points (Eq. 19c, 22c): the centre, and for
    /// each of the N state directions and the E noise directions the images of ±h times that
    /// column of the square-root factor. `A` must be `N + E`.
    #[allow(clippy::type_complexity)]
    fn images<const D: usize, const E: usize, const A: usize>(
        &self,
        sqrt_noise: &SMatrix<f64, E, E>,
        g: impl Fn(&SVector<f64, N>, &SVector<f64, E>) -> SVector<f64, D>,
        what: &'static str,
    ) -> Result<(SVector<f64, D>, SMatrix<f64, D, A>, SMatrix<f64, D, A>), FilterError> {
        let zero = SVector::<f64, E>::zeros();
        let y0 = g(&self.x, &zero);
        let mut plus = SMatrix::<f64, D, A>::zeros();
        let mut minus = SMatrix::<f64, D, A>::zeros();
        for j in 0..N {
            let d = self.s.column(j) * H;
            plus.set_column(j, &g(&(self.x + d), &zero));
            minus.set_column(j, &g(&(self.x - d), &zero));
        }
        for j in 0..E {
            let d = sqrt_noise.column(j) * H;
            plus.set_column(N + j, &g(&self.x, &d.into_owned()));
            minus.set_column(N + j, &g(&self.x, &(-d).into_owned()));
        }
        let finite = y0
            .iter()
            .chain(plus.iter())
            .chain(minus.iter())
            .all(|v| v.is_finite());
        if !finite {
            return Err(FilterError::NotFinite(what));
        }
        Ok((y0, plus, minus))
    }

    /// The weighted mean of points around `center` (Eq. 20a/23a), angles averaged as wrapped
    /// offsets from the centre point.
    fn mean<const D: usize, const P: usize>(
        center: &SVector<f64, D>,
        plus: &SMatrix<f64, D, P>,
        minus: &SMatrix<f64, D, P>,
        l: usize,
        mask: &[bool; D],
    ) -> SVector<f64, D> {
        // The centre's weight (h² − L)/h² multiplies its own offset from itself, zero: only the
        // 2L outer points contribute, each with 1/(2h²).
        let wi = 1.0 / (2.0 * H * H);
        let mut acc = SVector::<f64, D>::zeros();
        for j in 0..l {
            acc += (diff(&plus.column(j).into_owned(), center, mask)
                + diff(&minus.column(j).into_owned(), center, mask))
                * wi;
        }
        let mut m = center + acc;
        for i in 0..D {
            if mask[i] {
                m[i] = wrap(m[i]);
            }
        }
        m
    }

    /// The first- and second-order columns (Eq. 20b–c, 23b–c): `c1[:, j] = (y⁺ − y⁻)/(2h)`,
    /// `c2[:, j] = √(h²−1)/(2h²)·(y⁺ + y⁻ − 2y⁰)`.
    fn columns<const D: usize, const P: usize>(
        center: &SVector<f64, D>,
        plus: &SMatrix<f64, D, P>,
        minus: &SMatrix<f64, D, P>,
        mask: &[bool; D],
    ) -> (SMatrix<f64, D, P>, SMatrix<f64, D, P>) {
        let c1w = 1.0 / (2.0 * H);
        let c2w = (H * H - 1.0).sqrt() / (2.0 * H * H);
        let mut c1 = SMatrix::<f64, D, P>::zeros();
        let mut c2 = SMatrix::<f64, D, P>::zeros();
        for j in 0..P {
            let p = plus.column(j).into_owned();
            let m = minus.column(j).into_owned();
            c1.set_column(j, &(diff(&p, &m, mask) * c1w));
            c2.set_column(
                j,
                &((diff(&p, center, mask) + diff(&m, center, mask)) * c2w),
            );
        }
        (c1, c2)
    }

    /// Time update (Eq. 19–21): `f(x, w)` moves the state; `sqrt_q` is chol(R_w) of the
    /// process noise `w` (Q components). `W` must be `N + Q` and `W2` must be `2·(N + Q)`
    /// (stable Rust cannot compute them from `N` and `Q`).
    pub fn predict<const Q: usize, const W: usize, const W2: usize>(
        &mut self,
        sqrt_q: &SMatrix<f64, Q, Q>,
        f: impl Fn(&SVector<f64, N>, &SVector<f64, Q>) -> SVector<f64, N>,
    ) -> Result<(), FilterError> {
        debug_assert!(W == N + Q && W2 == 2 * W);
        let (y0, plus, minus) = self.images::<N, Q, W>(sqrt_q, f, "process")?;
        let mean = Self::mean(&y0, &plus, &minus, W, &self.angles);
        // Second-order columns are taken about the propagated centre point.
        let (c1, c2) = Self::columns(&y0, &plus, &minus, &self.angles);
        let s = spread::<N, W, W2>(&c1, &c2);
        if !positive_diagonal(&s) {
            return Err(FilterError::NotPositiveDefinite("predicted"));
        }
        self.x = mean;
        self.s = s;
        Ok(())
    }

    /// Measurement update (Eq. 22–25) with measurement `y` (M components, `y_angles` saying
    /// which are angles), model `h(x, n)` and chol(R_n) of the measurement noise `n` (R
    /// components). `V` must be `N + R`; `K3` must be `N + R + (N + R)`. An innovation whose
    /// squared Mahalanobis distance exceeds `gate` is not applied (pass `f64::INFINITY` to take
    /// every measurement).
    #[allow(clippy::too_many_arguments)]
    pub fn update<const M: usize, const R: usize, const V: usize, const K3: usize>(
        &mut self,
        y: &SVector<f64, M>,
        y_angles: &[bool; M],
        sqrt_r: &SMatrix<f64, R, R>,
        gate: f64,
        h: impl Fn(&SVector<f64, N>, &SVector<f64, R>) -> SVector<f64, M>,
    ) -> Result<Innovation<M>, FilterError> {
        debug_assert!(V == N + R && K3 == 2 * V);
        let (y0, plus, minus) = self.images::<M, R, V>(sqrt_r, h, "measurement")?;
        let y_mean = Self::mean(&y0, &plus, &minus, V, y_angles);
        let (c1, c2) = Self::columns(&y0, &plus, &minus, y_angles);
        let sy = spread::<M, V, K3>(&c1, &c2);
        if !positive_diagonal(&sy) {
            return Err(FilterError::NotPositiveDefinite("innovation"));
        }
        // P_xy = S⁻ · S_yx⁽¹⁾ᵀ (Eq. 24a with √W^c1): the state columns of c1.
        let mut c1x = SMatrix::<f64, M, N>::zeros();
        for j in 0..N {
            c1x.set_column(j, &c1.column(j));
        }
        let pxy: SMatrix<f64, N, M> = self.s * c1x.transpose();
        // K = (P_xy / S_yᵀ) / S_y (Eq. 24b): two triangular solves.
        let syt = sy.transpose();
        let kt_tmp = sy
            .solve_lower_triangular(&pxy.transpose())
            .ok_or(FilterError::NotPositiveDefinite("innovation"))?;
        let kt = syt
            .solve_upper_triangular(&kt_tmp)
            .ok_or(FilterError::NotPositiveDefinite("innovation"))?;
        let k: SMatrix<f64, N, M> = kt.transpose();
        let residual = diff(y, &y_mean, y_angles);
        let z = sy
            .solve_lower_triangular(&residual)
            .ok_or(FilterError::NotPositiveDefinite("innovation"))?;
        let mahalanobis2 = z.norm_squared();
        if mahalanobis2.is_nan() || mahalanobis2 > gate {
            return Ok(Innovation {
                residual,
                mahalanobis2,
                applied: false,
            });
        }
        // S = qr{[S⁻ − K·S_yx⁽¹⁾, K·S_yn⁽¹⁾, K·S_y⁽²⁾]} (Eq. 25b without downdates).
        let mut full = SMatrix::<f64, N, K3>::zeros();
        let kc1 = k * c1;
        let kc2 = k * c2;
        for j in 0..N {
            full.set_column(j, &(self.s.column(j) - kc1.column(j)));
        }
        for j in N..V {
            full.set_column(j, &kc1.column(j));
        }
        for j in 0..V {
            full.set_column(V + j, &kc2.column(j));
        }
        let s = tria(&full, K3);
        if !positive_diagonal(&s) {
            return Err(FilterError::NotPositiveDefinite("updated"));
        }
        self.x += k * residual;
        self.s = s;
        self.wrap_state();
        Ok(Innovation {
            residual,
            mahalanobis2,
            applied: true,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
    use proptest::prelude::*;

    #[test]
    fn tria_gives_a_square_root_of_a_times_a_transposed() {
        let a = SMatrix::<f64, 3, 6>::from_row_slice(&[
            1.0, 2.0, 0.5, -1.0, 0.0, 3.0, //
            0.0, 1.0, -2.0, 4.0, 1.0, 0.0, //
            2.0, 0.0, 1.0, 1.0, -1.0, 0.5,
        ]);
        let s = tria(&a, 6);
        assert!((s * s.transpose() - a * a.transpose()).norm() < 1e-12);
        for r in 0..3 {
            for c in r + 1..3 {
                assert_eq!(s[(r, c)], 0.0);
            }
            assert!(s[(r, r)] > 0.0);
        }
    }

    /// A linear model: the CDKF's second-order terms vanish and it must equal the Kalman
    /// filter to rounding, step by step.
    #[test]
    fn on_a_linear_model_it_is_the_kalman_filter() {
        let a = Matrix2::new(1.0, 0.1, 0.0, 0.98);
        let c = SMatrix::<f64, 1, 2>::new(1.0, 0.5);
        let q = Matrix2::new(0.02, 0.005, 0.005, 0.01);
        let r: f64 = 0.09;
        let sqrt_q = q.cholesky().unwrap().l();
        let sqrt_r = SMatrix::<f64, 1, 1>::new(r.sqrt());
        let x0 = Vector2::new(1.0, -0.5);
        let p0 = Matrix2::new(0.5, 0.1, 0.1, 0.3);
        let mut f = SrCdkf::new(x0, p0.cholesky().unwrap().l(), [false; 2]);
        let (mut xk, mut pk) = (x0, p0);
        for k in 0..50 {
            let u = (k as f64 * 0.3).sin();
            f.predict::<2, 4, 8>(&sqrt_q, |x, w| a * x + Vector2::new(0.0, 0.1 * u) + w)
                .unwrap();
            xk = a * xk + Vector2::new(0.0, 0.1 * u);
            pk = a * pk * a.transpose() + q;
            let y = SVector::<f64, 1>::new((k as f64 * 0.7).cos());
            let inn = f
                .update::<1, 1, 3, 6>(&y, &[false], &sqrt_r, f64::INFINITY, |x, n| c * x + n)
                .unwrap();
            let s = (c * pk * c.transpose())[(0, 0)] + r;
            let kg = pk * c.transpose() / s;
            let nu = y[0] - (c * xk)[(0, 0)];
            xk += kg * nu;
            pk -= kg * c * pk;
            assert!((inn.mahalanobis2 - nu * nu / s).abs() < 1e-9);
            assert!((f.x - xk).norm() < 1e-9, "step {k}: {} vs {}", f.x, xk);
            assert!((f.covariance() - pk).norm() < 1e-9, "step {k}");
        }
    }

    /// The plain (non-square-root) CDKF of Nørgaard et al., written independently with full
    /// covariances, as the reference for the square-root form on a nonlinear model.
    struct Cdkf {
        x: Vector3<f64>,
        p: Matrix3<f64>,
    }

    fn unicycle(x: &Vector3<f64>, w: &Vector3<f64>, v: f64, om: f64, dt: f64) -> Vector3<f64> {
        let th = x[2] + 0.5 * om * dt;
        Vector3::new(
            x[0] + v * dt * th.cos() + w[0],
            x[1] + v * dt * th.sin() + w[1],
            wrap(x[2] + om * dt + w[2]),
        )
    }

    impl Cdkf {
        fn predict(&mut self, q: &Matrix3<f64>, v: f64, om: f64, dt: f64) {
            // Augmented sigma points of [x; w] with covariance diag(P, Q).
            let h2 = H * H;
            let sx = self.p.cholesky().unwrap().l();
            let sq = q.cholesky().unwrap().l();
            let z = Vector3::zeros();
            let y0 = unicycle(&self.x, &z, v, om, dt);
            let mut ys = Vec::new();
            for j in 0..3 {
                let d = sx.column(j) * H;
                ys.push((
                    unicycle(&(self.x + d), &z, v, om, dt),
                    unicycle(&(self.x - d), &z, v, om, dt),
                ));
            }
            for j in 0..3 {
                let d: Vector3<f64> = sq.column(j) * H;
                ys.push((
                    unicycle(&self.x, &d, v, om, dt),
                    unicycle(&self.x, &-d, v, om, dt),
                ));
            }
            let off = |a: &Vector3<f64>, b: &Vector3<f64>| {
                let mut d = a - b;
                d[2] = wrap(d[2]);
                d
            };
            let mut mean = Vector3::zeros();
            for (p, m) in &ys {
                mean += (off(p, &y0) + off(m, &y0)) / (2.0 * h2);
            }
            let mut m = y0 + mean;
            m[2] = wrap(m[2]);
            let mut p = Matrix3::zeros();
            for (yp, ym) in &ys {
                let d1 = off(yp, ym);
                let d2 = off(yp, &y0) + off(ym, &y0);
                p += d1 * d1.transpose() / (4.0 * h2)
                    + d2 * d2.transpose() * (h2 - 1.0) / (4.0 * h2 * h2);
            }
            self.x = m;
            self.p = p;
        }
    }

    proptest! {
        /// On the AGV's nonlinear motion model the square-root filter and the plain CDKF agree:
        /// the square root is only a different way to carry the same covariance.
        #[test]
        fn square_root_form_equals_the_plain_cdkf(v in -1.5f64..1.5, om in -0.5f64..0.5, th in -3.1f64..3.1,
                                                  steps in 1usize..20) {
            let q = Matrix3::from_diagonal(&Vector3::new(4e-6, 4e-6, 4e-6));
            let p0 = Matrix3::new(1e-4, 2e-5, 0.0, 2e-5, 2e-4, 1e-5, 0.0, 1e-5, 3e-4);
            let x0 = Vector3::new(2.0, -1.0, th);
            let mut sr = SrCdkf::new(x0, p0.cholesky().unwrap().l(), [false, false, true]);
            let mut plain = Cdkf { x: x0, p: p0 };
            let sq = q.cholesky().unwrap().l();
            for _ in 0..steps {
                sr.predict::<3, 6, 12>(&sq, |x, w| unicycle(x, w, v, om, 0.1)).unwrap();
                plain.predict(&q, v, om, 0.1);
            }
            let mut dx = sr.x - plain.x;
            dx[2] = wrap(dx[2]);
            prop_assert!(dx.norm() < 1e-12);
            prop_assert!((sr.covariance() - plain.p).norm() < 1e-12 * plain.p.norm().max(1.0));
        }
    }

    #[test]
    fn angles_wrap_through_the_seam_and_the_gate_rejects_outliers() {
        // The AGV points at 179.9° and turns left through ±180°.
        let x0 = Vector3::new(0.0, 0.0, 179.9f64.to_radians());
        let s0 = Matrix3::from_diagonal(&Vector3::new(0.01, 0.01, 0.01));
        let mut f = SrCdkf::new(x0, s0, [false, false, true]);
        let sq = Matrix3::from_diagonal(&Vector3::new(0.002, 0.002, 0.002));
        for _ in 0..10 {
            f.predict::<3, 6, 12>(&sq, |x, w| unicycle(x, w, 0.0, 0.1, 0.1))
                .unwrap();
        }
        let expected = wrap(179.9f64.to_radians() + 0.1);
        assert!((wrap(f.x[2] - expected)).abs() < 1e-9, "{}", f.x[2]);
        assert!(f.x[2] < 0.0, "wrapped into (−π, π]");
        // A measurement across the seam is a small residual, not 2π.
        let sr = Matrix3::from_diagonal(&Vector3::new(0.002, 0.002, 0.002));
        let y = Vector3::new(0.0, 0.0, wrap(expected + 0.001));
        let inn = f
            .update::<3, 3, 6, 12>(&y, &[false, false, true], &sr, 16.0, |x, n| x + n)
            .unwrap();
        assert!(inn.applied && inn.residual[2].abs() < 0.01);
        // A measurement 1 m off is rejected by a χ² gate and leaves the state alone.
        let before = f;
        let inn = f
            .update::<3, 3, 6, 12>(
                &Vector3::new(1.0, 0.0, y[2]),
                &[false, false, true],
                &sr,
                16.0,
                |x, n| x + n,
            )
            .unwrap();
        assert!(!inn.applied && inn.mahalanobis2 > 16.0);
        assert_eq!(f, before);
    }

    #[test]
    fn a_model_that_returns_nan_is_an_error_and_changes_nothing() {
        let mut f = SrCdkf::new(
            Vector3::zeros(),
            Matrix3::identity() * 0.1,
            [false, false, true],
        );
        let before = f;
        let sq = Matrix3::identity() * 0.01;
        assert_eq!(
            f.predict::<3, 6, 12>(&sq, |_, _| Vector3::new(f64::NAN, 0.0, 0.0)),
            Err(FilterError::NotFinite("process"))
        );
        assert_eq!(f, before);
    }
}
