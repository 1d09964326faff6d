//! The three calibrations of docs/design.md §3.4–3.7, as least-squares solvers on measured data.
//!
//! - [`place_target`]: the target's LEDs from the CMM frame into the world (laser tracker)
//!   frame, by the rigid transform that maps the ball seats measured in both (Kabsch, with the
//!   reflection guard).
//! - [`rotation_centre`]: the platform's rotation centre in the camera frame from views of two
//!   targets at each of several AGV stations (the paper's Eq. 2–8).
//! - [`control_centre`]: the rotation centre's place on the AGV from stations with laser
//!   tracker ground truth (the paper's Eq. 9), and, beyond the paper, the platform's yaw zero
//!   and a similarity about the target (range scale and bearing) that absorbs what the
//!   camera's lab calibration left (focal length, principal point).
//!
//! Every solver refuses input that does not determine its unknowns, with an error that says
//! what is missing, and reports the residual of every input row.

use crate::mounting::Mounting;
use crate::pnp::Pose;
use crate::sr_cdkf::wrap;
use nalgebra::{DMatrix, DVector, Matrix2, Matrix3, Rotation2, Rotation3, Vector2, Vector3};

/// Input a calibration cannot be computed from.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// Too few rows.
    #[error("{got} {what}: at least {need} are needed")]
    TooFew {
        /// What was counted.
        what: &'static str,
        /// How many there are.
        got: usize,
        /// How many are needed.
        need: usize,
    },
    /// A value is not a number.
    #[error("{0} is not a number")]
    NotFinite(String),
    /// The rows do not fix the unknowns.
    #[error("{0}")]
    Degenerate(String),
}

/// A rigid transform `p_world = r·p + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    /// Rotation.
    pub r: Rotation3<f64>,
    /// Translation, m.
    pub t: Vector3<f64>,
}

impl Rigid {
    /// Maps a point.
    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.r * p + self.t
    }
}

/// The target placed in the world.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetPlacement {
    /// CMM → world.
    pub transform: Rigid,
    /// Each ball's residual `|R·p_cmm + t − p_world|`, m, in input order.
    pub residuals_m: Vec<f64>,
    /// Their RMS, m.
    pub rms_m: f64,
}

fn finite3(v: &Vector3<f64>, what: impl Fn() -> String) -> Result<(), CalibrationError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(CalibrationError::NotFinite(what()))
    }
}

/// docs/design.md §3.4: the rigid transform CMM → world from ball seats measured in both frames
/// (`balls[i] = (cmm, world)`, m), by SVD (Kabsch), with the reflection guard. Refuses fewer
/// than 3 balls, and balls that lie on a line (spread across the line under 1 mm).
pub fn place_target(
    balls: &[(Vector3<f64>, Vector3<f64>)],
) -> Result<TargetPlacement, CalibrationError> {
    if balls.len() < 3 {
        return Err(CalibrationError::TooFew {
            what: "balls",
            got: balls.len(),
            need: 3,
        });
    }
    for (i, (c, w)) in balls.iter().enumerate() {
        finite3(c, || format!("ball {}'s CMM coordinate", i + 1))?;
        finite3(w, || format!("ball {}'s world coordinate", i + 1))?;
    }
    let n = balls.len() as f64;
    let pc = balls.iter().map(|b| b.0).sum::<Vector3<f64>>() / n;
    let pw = balls.iter().map(|b| b.1).sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    let mut spread = Matrix3::zeros();
    for (c, w) in balls {
        h += (c - pc) * (w - pw).transpose();
        spread += (c - pc) * (c - pc).transpose();
    }
    // Collinear balls leave the rotation about their line free.
    let mut s = spread
        .symmetric_eigen()
        .eigenvalues
        .map(|v| (v / n).max(0.0).sqrt());
    s.as_mut_slice().sort_by(|a, b| b.total_cmp(a));
    if s[1] < 1e-3 {
        return Err(CalibrationError::Degenerate(format!(
            "the balls lie on a line (they spread {:.2} mm across it): the rotation about it is \
             not fixed; use at least 3 balls not in a line",
            s[1] * 1e3
        )));
    }
    let svd = h.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err(CalibrationError::Degenerate(
            "the SVD did not converge".into(),
        ));
    };
    let v = vt.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let r = Rotation3::from_matrix_unchecked(r);
    let transform = Rigid { r, t: pw - r * pc };
    let residuals_m: Vec<f64> = balls
        .iter()
        .map(|(c, w)| (transform.apply(c) - w).norm())
        .collect();
    let rms_m = (residuals_m.iter().map(|e| e * e).sum::<f64>() / n).sqrt();
    Ok(TargetPlacement {
        transform,
        residuals_m,
        rms_m,
    })
}

/// The rotation centre in the camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RotationCentreFit {
    /// `X_cen_cam`, m.
    pub rotation_centre_cam_m: Vector3<f64>,
    /// The direction (camera frame) along which the views do not fix the centre: the
    /// platform's axis when it only pans (the centre is then the point of the axis nearest
    /// the camera centre, and only its place in the horizontal plane matters). `None` when all
    /// three coordinates are fixed.
    pub free_axis: Option<Vector3<f64>>,
    /// Per station, the largest distance between the world rotation centres its views give
    /// (Eq. 5–6 disagree by this much), m.
    pub residuals_m: Vec<f64>,
    /// RMS of the horizontal disagreement over all view pairs, m.
    pub rms_m: f64,
}

/// docs/design.md §3.5 (Eq. 2–8): each station is the AGV standing still with the camera's poses
/// (world → camera) of ≥ 2 views (two targets, or one target from two platform angles). All
/// views of a station must put the rotation centre `Rᵀ(X − t)` at one world point: linear in
/// `X`, solved by least squares over all stations.
pub fn rotation_centre(stations: &[Vec<Pose>]) -> Result<RotationCentreFit, CalibrationError> {
    let pairs: usize = stations.iter().map(|s| s.len().saturating_sub(1)).sum();
    if pairs < 2 {
        return Err(CalibrationError::TooFew {
            what: "pairs of views (a station with k views gives k − 1)",
            got: pairs,
            need: 2,
        });
    }
    let mut a = DMatrix::zeros(3 * pairs, 3);
    let mut b = DVector::zeros(3 * pairs);
    let mut row = 0;
    for (i, s) in stations.iter().enumerate() {
        for (k, p) in s.iter().enumerate() {
            let bad =
                !(p.r.matrix().iter().all(|v| v.is_finite()) && p.t.iter().all(|v| v.is_finite()));
            if bad {
                return Err(CalibrationError::NotFinite(format!(
                    "station {}'s view {}",
                    i + 1,
                    k + 1
                )));
            }
        }
        let Some(first) = s.first() else { continue };
        let r1 = first.r.inverse();
        for p in &s[1..] {
            let r2 = p.r.inverse();
            // R1ᵀ(X − t1) = R2ᵀ(X − t2)  ⇔  (R1ᵀ − R2ᵀ)·X = R1ᵀ·t1 − R2ᵀ·t2.
            let m = r1.matrix() - r2.matrix();
            let rhs = r1 * first.t - r2 * p.t;
            a.fixed_view_mut::<3, 3>(row, 0).copy_from(&m);
            b.fixed_rows_mut::<3>(row).copy_from(&rhs);
            row += 3;
        }
    }
    let svd = a.clone().svd(true, true);
    let (Some(u), Some(vt)) = (svd.u.as_ref(), svd.v_t.as_ref()) else {
        return Err(CalibrationError::Degenerate(
            "the SVD did not converge".into(),
        ));
    };
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| svd.singular_values[j].total_cmp(&svd.singular_values[i]));
    let sv = |k: usize| svd.singular_values[order[k]];
    // The views' rotations differ by angles; below ~0.5° between them the centre is not fixed
    // to better than metres.
    let tol = 1e-2;
    if sv(1) < tol {
        return Err(CalibrationError::Degenerate(format!(
            "the views do not fix the rotation centre (their rotations differ by {:.2}° at \
             most): turn the platform between the views of a station, by ≥ 20°",
            2.0 * (sv(0) / 2.0).min(1.0).asin().to_degrees()
        )));
    }
    let rank = if sv(2) < tol { 2 } else { 3 };
    // Minimum-norm least squares over the directions the views fix.
    let mut x = Vector3::zeros();
    for &k in &order[..rank] {
        let uk = u.column(k);
        let vk = Vector3::new(vt[(k, 0)], vt[(k, 1)], vt[(k, 2)]);
        x += vk * (uk.dot(&b) / svd.singular_values[k]);
    }
    let free_axis = (rank == 2).then(|| {
        let k = order[2];
        Vector3::new(vt[(k, 0)], vt[(k, 1)], vt[(k, 2)])
    });
    let mut residuals_m = Vec::with_capacity(stations.len());
    let (mut sum2, mut count) = (0.0, 0usize);
    for s in stations {
        let centres: Vec<Vector3<f64>> = s.iter().map(|p| p.r.inverse() * (x - p.t)).collect();
        let mut worst = 0.0f64;
        for c in centres.iter().skip(1) {
            let d = c - centres[0];
            worst = worst.max(d.norm());
            sum2 += d[0] * d[0] + d[1] * d[1];
            count += 1;
        }
        residuals_m.push(worst);
    }
    Ok(RotationCentreFit {
        rotation_centre_cam_m: x,
        free_axis,
        residuals_m,
        rms_m: (sum2 / count.max(1) as f64).sqrt(),
    })
}

/// One station of the control-centre calibration: what vision reported while the AGV stood
/// there (averaged), and what the laser tracker measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlStation {
    /// The rotation centre in the world, from vision, m.
    pub rotation_centre_m: Vector2<f64>,
    /// The AGV's yaw from vision (camera yaw − platform angle, no yaw offset applied), rad.
    pub yaw_rad: f64,
    /// The centre of the target vision saw, world, m.
    pub target_m: Vector2<f64>,
    /// The control centre, laser tracker, m.
    pub truth_m: Vector2<f64>,
    /// The AGV's yaw from the laser tracker (two ball seats, Fig. 13), rad, if measured.
    pub truth_yaw_rad: Option<f64>,
    /// The covariance vision reported for the rotation centre (the mean of its per-frame
    /// covariance), m²: stations are weighted by its inverse. Only relative sizes matter;
    /// `None` weighs the station as 1 mm² round.
    pub cov_m2: Option<Matrix2<f64>>,
}

/// What the control-centre calibration fits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ControlFit {
    /// The paper's Eq. 9: the rotation centre's offset only (and the yaw offset when the
    /// stations have truth yaw).
    Offset,
    /// The offset, the yaw offset, and the similarity about the target (range scale, bearing)
    /// that absorbs the camera's intrinsic calibration residual.
    #[default]
    Full,
}

/// The vision corrections of the control-centre calibration: where the rotation centre
/// really is, given where vision puts it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VisionCorrection {
    /// Distances from the target are multiplied by this (to first order the true focal
    /// length over the calibrated one).
    pub range_scale: f64,
    /// ... and turned about the target by this, rad (a principal-point residual).
    pub bearing_offset_rad: f64,
}

impl Default for VisionCorrection {
    fn default() -> Self {
        Self {
            range_scale: 1.0,
            bearing_offset_rad: 0.0,
        }
    }
}

impl VisionCorrection {
    /// The linear map about the target.
    pub fn matrix(&self) -> Matrix2<f64> {
        Rotation2::new(self.bearing_offset_rad).into_inner() * self.range_scale
    }

    /// The corrected rotation-centre pose and covariance (yaw unchanged), seen with the target
    /// centred at `target_m`.
    pub fn apply(
        &self,
        pose: &Vector3<f64>,
        cov: &Matrix3<f64>,
        target_m: &Vector2<f64>,
    ) -> (Vector3<f64>, Matrix3<f64>) {
        let m = self.matrix();
        let p = target_m + m * (pose.fixed_rows::<2>(0) - target_m);
        let mut j = Matrix3::identity();
        j.fixed_view_mut::<2, 2>(0, 0).copy_from(&m);
        (Vector3::new(p[0], p[1], pose[2]), j * cov * j.transpose())
    }
}

/// The result of the control-centre calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlCentreFit {
    /// The rotation centre's place on the AGV.
    pub mounting: Mounting,
    /// The platform's yaw zero: AGV yaw = camera yaw − platform angle − this, rad (0 without
    /// truth yaw).
    pub yaw_offset_rad: f64,
    /// The vision correction (neutral for [`ControlFit::Offset`]).
    pub correction: VisionCorrection,
    /// Per station, the control centre's residual (corrected vision − truth), m.
    pub residuals_m: Vec<Vector2<f64>>,
    /// Per station with truth yaw, the yaw residual, rad.
    pub yaw_residuals_rad: Vec<Option<f64>>,
    /// RMS of the position residuals, m.
    pub rms_m: f64,
}

impl ControlCentreFit {
    /// The paper's (ρ_t, θ_t): the control centre from the rotation centre in polar form
    /// (Eq. 9), m and rad.
    pub fn polar(&self) -> (f64, f64) {
        let o = -self.mounting.rotation_centre_body_m;
        (o.norm(), o[1].atan2(o[0]))
    }
}

/// docs/design.md §3.6 (Eq. 9) and §3.7: from ≥ 3 stations (≥ 4 for [`ControlFit::Full`]), the
/// rotation centre's offset `(a, b)` on the AGV, the yaw offset (the circular mean of vision
/// yaw − truth yaw where truth yaw was measured), and for `Full` the similarity about the
/// target, by linear least squares on
/// `truth = v + p·(v − T) + q·J·(v − T) − R(θ − δ)·(a, b)` (v: vision's rotation centre,
/// T: the target, J: a quarter turn; `1 + p = s cos λ`, `q = s sin λ`).
pub fn control_centre(
    stations: &[ControlStation],
    fit: ControlFit,
) -> Result<ControlCentreFit, CalibrationError> {
    let need = match fit {
        ControlFit::Offset => 3,
        ControlFit::Full => 4,
    };
    if stations.len() < need {
        return Err(CalibrationError::TooFew {
            what: "stations",
            got: stations.len(),
            need,
        });
    }
    for (i, s) in stations.iter().enumerate() {
        let ok = s.rotation_centre_m.iter().all(|v| v.is_finite())
            && s.target_m.iter().all(|v| v.is_finite())
            && s.truth_m.iter().all(|v| v.is_finite())
            && s.yaw_rad.is_finite()
            && s.truth_yaw_rad.is_none_or(f64::is_finite)
            && s.cov_m2.is_none_or(|c| c.iter().all(|v| v.is_finite()));
        if !ok {
            return Err(CalibrationError::NotFinite(format!("station {}", i + 1)));
        }
        if s.cov_m2.is_some_and(|c| c.cholesky().is_none()) {
            return Err(CalibrationError::Degenerate(format!(
                "station {}'s covariance is not positive definite",
                i + 1
            )));
        }
    }
    let (sin, cos) = stations
        .iter()
        .filter_map(|s| s.truth_yaw_rad.map(|t| wrap(s.yaw_rad - t).sin_cos()))
        .fold((0.0, 0.0), |(a, b), (s, c)| (a + s, b + c));
    let yaw_offset_rad = if cos == 0.0 && sin == 0.0 {
        0.0
    } else {
        sin.atan2(cos)
    };
    let cols = if fit == ControlFit::Full { 4 } else { 2 };
    let n = stations.len();
    let mut a = DMatrix::zeros(2 * n, cols);
    let mut b = DVector::zeros(2 * n);
    for (i, s) in stations.iter().enumerate() {
        let (sn, cs) = wrap(s.yaw_rad - yaw_offset_rad).sin_cos();
        // −R(θ)·(a, b)
        a[(2 * i, 0)] = -cs;
        a[(2 * i, 1)] = sn;
        a[(2 * i + 1, 0)] = -sn;
        a[(2 * i + 1, 1)] = -cs;
        if fit == ControlFit::Full {
            let d = s.rotation_centre_m - s.target_m;
            a[(2 * i, 2)] = d[0];
            a[(2 * i + 1, 2)] = d[1];
            a[(2 * i, 3)] = -d[1];
            a[(2 * i + 1, 3)] = d[0];
        }
        let r = s.truth_m - s.rotation_centre_m;
        b[2 * i] = r[0];
        b[2 * i + 1] = r[1];
        // Whiten the station's two rows by its covariance: L⁻¹ with cov = L·Lᵀ.
        let l = s
            .cov_m2
            .and_then(|c| c.cholesky())
            .map_or(Matrix2::identity() * 1e-3, |c| c.l());
        if let Some(w) = l.try_inverse() {
            let rows = w * a.rows(2 * i, 2);
            a.rows_mut(2 * i, 2).copy_from(&rows);
            let rb = w * b.rows(2 * i, 2);
            b.rows_mut(2 * i, 2).copy_from(&rb);
        }
    }
    // Scale the columns (metres vs. metres per metre of range) before the rank test.
    let norms: Vec<f64> = (0..cols).map(|k| a.column(k).norm().max(1e-12)).collect();
    let mut scaled = a.clone();
    for (k, nk) in norms.iter().enumerate() {
        scaled.column_mut(k).scale_mut(1.0 / nk);
    }
    let svd = scaled.svd(true, true);
    let smax = svd.singular_values.max();
    let smin = svd.singular_values.min();
    if smin < 1e-3 * smax {
        return Err(CalibrationError::Degenerate(match fit {
            ControlFit::Offset => "the stations do not fix the offset: turn the AGV between \
                                   stations"
                .into(),
            ControlFit::Full => "the stations do not separate the range scale and bearing from \
                                 the offset: use stations at different distances (≥ 2 m apart) \
                                 and AGV headings"
                .into(),
        }));
    }
    let x = svd
        .solve(&b, 1e-12)
        .map_err(|e| CalibrationError::Degenerate(e.to_string()))?;
    let x: Vec<f64> = x.iter().zip(&norms).map(|(v, n)| v / n).collect();
    let mounting = Mounting {
        rotation_centre_body_m: Vector2::new(x[0], x[1]),
    };
    let correction = if fit == ControlFit::Full {
        let (p, q) = (x[2], x[3]);
        VisionCorrection {
            range_scale: ((1.0 + p).powi(2) + q * q).sqrt(),
            bearing_offset_rad: q.atan2(1.0 + p),
        }
    } else {
        VisionCorrection::default()
    };
    let residuals_m: Vec<Vector2<f64>> = stations
        .iter()
        .map(|s| {
            let pose = Vector3::new(
                s.rotation_centre_m[0],
                s.rotation_centre_m[1],
                s.yaw_rad - yaw_offset_rad,
            );
            let (v, _) = correction.apply(&pose, &Matrix3::zeros(), &s.target_m);
            let (cc, _) = mounting.to_control_centre(&v, &Matrix3::zeros());
            cc.fixed_rows::<2>(0) - s.truth_m
        })
        .collect();
    let yaw_residuals_rad = stations
        .iter()
        .map(|s| {
            s.truth_yaw_rad
                .map(|t| wrap(s.yaw_rad - yaw_offset_rad - t))
        })
        .collect();
    let rms_m = (residuals_m.iter().map(|r| r.norm_squared()).sum::<f64>() / n as f64).sqrt();
    Ok(ControlCentreFit {
        mounting,
        yaw_offset_rad,
        correction,
        residuals_m,
        yaw_residuals_rad,
        rms_m,
    })
}

/// One vision result, for the vibration measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VisionSample {
    /// Exposure time, s.
    pub t_s: f64,
    /// The rotation-centre pose `[x, y, θ]` (m, m, rad).
    pub pose: Vector3<f64>,
    /// The covariance vision reported with it.
    pub cov: Matrix3<f64>,
}

/// What vision does while the AGV stands: how much it spreads beyond the covariance it
/// reports, and how its errors are correlated from frame to frame — the fusion node's
/// `--vision-vibration-mm/-deg` and `--vision-correlation`.
#[derive(Debug, Clone, PartialEq)]
pub struct VibrationFit {
    /// Frames used.
    pub frames: usize,
    /// Their typical interval (median), s.
    pub interval_s: f64,
    /// The spread of the poses: standard deviation of x, y (m) and yaw (rad).
    pub spread_sd: [f64; 3],
    /// What vision reported: the root of the mean reported variance, same units.
    pub reported_sd: [f64; 3],
    /// The spread beyond the reported covariance (0 where vision reports enough).
    pub extra_sd: [f64; 3],
    /// Where the rotation centre stood: the median position of the frames, world, m. Its
    /// distance from the target is where `extra_sd` holds (the fusion's
    /// `vision_vibration_at_m`, [`VibrationFit::distance_m`]).
    pub centre_m: [f64; 2],
    /// The autocorrelation of the position errors at lags of 1, 2, … frames.
    pub autocorrelation: Vec<f64>,
    /// The fitted correlation: `autocorrelation[k−1] ≈ share·φ^k`, φ = exp(−interval/τ).
    pub correlation: crate::node::VisionCorrelation,
    /// Frames left out as outliers: beyond [`OUTLIER_SIGMAS`] robust standard deviations
    /// (1.4826 × the median absolute deviation) of the median pose on any axis.
    pub outliers: usize,
    /// RMS of the autocorrelation's misfit to `share·φ^k` over the fitted lags.
    pub fit_rms: f64,
    /// The fit is not to be trusted: its misfit is above [`POOR_FIT_RMS`], or more than 5 % of
    /// the frames were outliers.
    pub poor_fit: bool,
}

impl VibrationFit {
    /// How far the rotation centre stood from the target placed at `p`, m.
    pub fn distance_m(&self, p: &crate::handover::Placement) -> f64 {
        (nalgebra::Vector2::new(self.centre_m[0], self.centre_m[1]) - p.centre_m).norm()
    }
}

/// A frame this many robust standard deviations from the median on any axis is an outlier.
pub const OUTLIER_SIGMAS: f64 = 5.0;
/// An autocorrelation misfit above this (RMS over the lags) makes the fit poor.
pub const POOR_FIT_RMS: f64 = 0.1;

/// The median of `v` (NaN for none).
fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Lags the vibration's autocorrelation is fitted over.
const VIBRATION_LAGS: usize = 10;

/// Measures vision's vibration from ≥ 100 frames taken while the AGV stands still: the spread
/// beyond the reported covariance, and a first-order Gauss–Markov fit of the autocorrelation
/// of the position errors (lags 1–10; frames whose spacing is not k intervals are skipped).
/// Robust: frames far from the median (a wrong correspondence, a reflection) are left out
/// first, by the median absolute deviation, which such outliers cannot inflate.
pub fn vibration(samples: &[VisionSample]) -> Result<VibrationFit, CalibrationError> {
    if samples.len() < 100 {
        return Err(CalibrationError::TooFew {
            what: "frames",
            got: samples.len(),
            need: 100,
        });
    }
    for (i, s) in samples.iter().enumerate() {
        if !(s.t_s.is_finite()
            && s.pose.iter().all(|v| v.is_finite())
            && s.cov.iter().all(|v| v.is_finite()))
        {
            return Err(CalibrationError::NotFinite(format!("frame {}", i + 1)));
        }
    }
    let mut dt: Vec<f64> = samples.windows(2).map(|w| w[1].t_s - w[0].t_s).collect();
    dt.sort_by(f64::total_cmp);
    let interval_s = dt[dt.len() / 2];
    if interval_s <= 0.0 {
        return Err(CalibrationError::Degenerate(
            "the frames are not in time order, or share their times".into(),
        ));
    }
    // Outliers out, by robust statistics: the median pose and the MAD per axis.
    let (sn, cs) = samples.iter().fold((0.0, 0.0), |(a, b), s| {
        (a + s.pose[2].sin(), b + s.pose[2].cos())
    });
    let yaw0 = sn.atan2(cs);
    let centre: [f64; 3] = [
        median(samples.iter().map(|s| s.pose[0]).collect()),
        median(samples.iter().map(|s| s.pose[1]).collect()),
        yaw0 + median(samples.iter().map(|s| wrap(s.pose[2] - yaw0)).collect()),
    ];
    let dev = |s: &VisionSample| {
        [
            s.pose[0] - centre[0],
            s.pose[1] - centre[1],
            wrap(s.pose[2] - centre[2]),
        ]
    };
    let robust_sd: [f64; 3] =
        std::array::from_fn(|j| 1.4826 * median(samples.iter().map(|s| dev(s)[j].abs()).collect()));
    let inliers: Vec<VisionSample> = samples
        .iter()
        .filter(|s| {
            let d = dev(s);
            (0..3).all(|j| robust_sd[j] <= 0.0 || d[j].abs() <= OUTLIER_SIGMAS * robust_sd[j])
        })
        .copied()
        .collect();
    let outliers = samples.len() - inliers.len();
    if inliers.len() < 100 {
        return Err(CalibrationError::TooFew {
            what: "frames that are not outliers",
            got: inliers.len(),
            need: 100,
        });
    }
    let samples = &inliers[..];
    let n = samples.len() as f64;
    let mean_xy = samples.iter().map(|s| s.pose.xy()).sum::<Vector2<f64>>() / n;
    let (sn, cs) = samples.iter().fold((0.0, 0.0), |(a, b), s| {
        (a + s.pose[2].sin(), b + s.pose[2].cos())
    });
    let mean_yaw = sn.atan2(cs);
    let residual = |s: &VisionSample| {
        let d = s.pose.xy() - mean_xy;
        [d[0], d[1], wrap(s.pose[2] - mean_yaw)]
    };
    let r: Vec<[f64; 3]> = samples.iter().map(residual).collect();
    let var: [f64; 3] = std::array::from_fn(|j| r.iter().map(|e| e[j] * e[j]).sum::<f64>() / n);
    let reported: [f64; 3] =
        std::array::from_fn(|j| samples.iter().map(|s| s.cov[(j, j)]).sum::<f64>() / n);
    let autocorrelation: Vec<f64> = (1..=VIBRATION_LAGS)
        .map(|k| {
            let (mut sum, mut count) = (0.0, 0usize);
            for i in 0..samples.len().saturating_sub(k) {
                let gap = samples[i + k].t_s - samples[i].t_s;
                if (gap - k as f64 * interval_s).abs() < 0.5 * interval_s {
                    for j in 0..2 {
                        if var[j] > 0.0 {
                            sum += r[i][j] * r[i + k][j] / var[j] / 2.0;
                        }
                    }
                    count += 1;
                }
            }
            if count == 0 {
                0.0
            } else {
                sum / count as f64
            }
        })
        .collect();
    // share·φ^k by least squares: for each φ on a fine grid the best share is linear.
    let mut best = (f64::INFINITY, 0.0, 0.0);
    for g in 1..1000 {
        let phi = g as f64 / 1000.0;
        let powers: Vec<f64> = (1..=VIBRATION_LAGS).map(|k| phi.powi(k as i32)).collect();
        let num: f64 = powers
            .iter()
            .zip(&autocorrelation)
            .map(|(p, a)| p * a)
            .sum();
        let den: f64 = powers.iter().map(|p| p * p).sum();
        let share = (num / den).clamp(0.0, 1.0);
        let sse: f64 = powers
            .iter()
            .zip(&autocorrelation)
            .map(|(p, a)| (a - share * p).powi(2))
            .sum();
        if sse < best.0 {
            best = (sse, share, phi);
        }
    }
    let (sse, share, phi) = best;
    let fit_rms = (sse / VIBRATION_LAGS as f64).sqrt();
    // Below 0.05 of correlation between neighbouring frames there is nothing to correct.
    let correlation = if share * phi < 0.05 {
        crate::node::VisionCorrelation::default()
    } else {
        crate::node::VisionCorrelation {
            share,
            tau_s: -interval_s / phi.ln(),
        }
    };
    Ok(VibrationFit {
        frames: samples.len(),
        interval_s,
        spread_sd: var.map(f64::sqrt),
        reported_sd: reported.map(f64::sqrt),
        extra_sd: std::array::from_fn(|j| (var[j] - reported[j]).max(0.0).sqrt()),
        centre_m: [centre[0], centre[1]],
        autocorrelation,
        correlation,
        outliers,
        fit_rms,
        poor_fit: fit_rms > POOR_FIT_RMS
            || outliers as f64 > 0.05 * (samples.len() + outliers) as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(state: &mut u64) -> f64 {
        *state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }

    #[test]
    fn the_target_transform_is_recovered_and_collinear_balls_refused() {
        let truth = Rigid {
            r: Rotation3::from_euler_angles(0.1, -0.2, 2.5),
            t: Vector3::new(3.0, -4.0, 1.2),
        };
        let cmm = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(0.56, 0.0, 0.0),
            Vector3::new(0.56, 0.32, 0.0),
            Vector3::new(0.0, 0.32, 0.02),
            Vector3::new(0.28, 0.16, 0.05),
        ];
        let mut s = 7u64;
        // 10 µm of laser-tracker noise per coordinate.
        let balls: Vec<_> = cmm
            .iter()
            .map(|c| {
                let n = Vector3::new(lcg(&mut s), lcg(&mut s), lcg(&mut s)) * 1e-5;
                (*c, truth.apply(c) + n)
            })
            .collect();
        let p = place_target(&balls).unwrap();
        assert!(p.transform.r.angle_to(&truth.r) < 1e-4);
        assert!((p.transform.t - truth.t).norm() < 5e-5);
        assert!(p.rms_m < 2e-5 && p.residuals_m.len() == 5, "{p:?}");
        // A mirror image has no proper rotation: the guard keeps R a rotation.
        assert!((p.transform.r.matrix().determinant() - 1.0).abs() < 1e-12);
        let line: Vec<_> = (0..4)
            .map(|k| {
                let c = Vector3::new(0.1 * k as f64, 0.0, 0.0);
                (c, truth.apply(&c))
            })
            .collect();
        let e = place_target(&line).unwrap_err();
        assert!(e.to_string().contains("line"), "{e}");
        assert!(matches!(
            place_target(&balls[..2]),
            Err(CalibrationError::TooFew { got: 2, .. })
        ));
    }

    /// The camera on a panning platform: at platform angle φ, with the AGV at (x, y, ψ).
    fn view(agv: (f64, f64, f64), phi: f64, x_cen_cam: &Vector3<f64>) -> Pose {
        // The platform's axis is world z through the rotation centre; the camera looks along
        // the platform's heading (optical axis horizontal), its centre at −R·x_cen_cam from
        // the rotation centre in camera axes.
        let yaw = agv.2 + phi;
        let pose = Pose::looking(Vector3::zeros(), yaw, 0.0, 0.0);
        let rc = Vector3::new(agv.0, agv.1, 1.5);
        // X_cam = R·X_w + t with X_cen_cam = R·rc + t.
        Pose {
            r: pose.r,
            t: x_cen_cam - pose.r * rc,
        }
    }

    #[test]
    fn the_rotation_centre_of_a_panning_camera_is_found_in_the_plane() {
        let x = Vector3::new(0.03, -0.12, -0.08);
        let stations: Vec<Vec<Pose>> = [(1.0, 2.0, 0.3), (-3.0, 0.5, 2.0), (4.0, -1.0, -1.0)]
            .iter()
            .map(|&agv| vec![view(agv, 0.2, &x), view(agv, 1.9, &x), view(agv, -1.2, &x)])
            .collect();
        let f = rotation_centre(&stations).unwrap();
        // Panning leaves the axis free (the camera's y axis here): x and z are fixed.
        let axis = f.free_axis.unwrap();
        assert!(axis[1].abs() > 0.999, "{axis}");
        assert!((f.rotation_centre_cam_m[0] - x[0]).abs() < 1e-9);
        assert!((f.rotation_centre_cam_m[2] - x[2]).abs() < 1e-9);
        assert!(f.rms_m < 1e-9 && f.residuals_m.len() == 3);
        // Views from one platform angle fix nothing.
        let same: Vec<Vec<Pose>> = vec![vec![view((1.0, 2.0, 0.3), 0.2, &x); 3]];
        assert!(matches!(
            rotation_centre(&same),
            Err(CalibrationError::Degenerate(_))
        ));
    }

    fn stations(
        mounting: &Mounting,
        correction: &VisionCorrection,
        yaw_offset: f64,
    ) -> Vec<ControlStation> {
        // Where vision puts the rotation centre: the inverse of the correction.
        let inv = correction.matrix().try_inverse().unwrap();
        let target = Vector2::new(0.0, 0.0);
        (0..12)
            .map(|k| {
                let d = 4.0 + 0.45 * k as f64;
                let bearing = (k as f64 * 0.7).sin() * 0.6;
                let yaw = std::f64::consts::PI + bearing + (k as f64 * 1.3).cos() * 0.5;
                let rc = target + Vector2::new(bearing.cos(), bearing.sin()) * d;
                let cc = mounting
                    .to_control_centre(&Vector3::new(rc[0], rc[1], yaw), &Matrix3::zeros())
                    .0;
                let seen = target + inv * (rc - target);
                ControlStation {
                    rotation_centre_m: seen,
                    yaw_rad: yaw + yaw_offset,
                    target_m: target,
                    truth_m: cc.fixed_rows::<2>(0).into_owned(),
                    truth_yaw_rad: Some(yaw),
                    cov_m2: Some(Matrix2::new(1e-6 * d, 0.0, 0.0, 4e-7)),
                }
            })
            .collect()
    }

    #[test]
    fn the_control_centre_calibration_recovers_offset_yaw_and_scale() {
        let m = Mounting {
            rotation_centre_body_m: Vector2::new(2.83, -0.12),
        };
        let c = VisionCorrection {
            range_scale: 1.0003,
            bearing_offset_rad: 8e-5,
        };
        let s = stations(&m, &c, 0.002);
        let f = control_centre(&s, ControlFit::Full).unwrap();
        assert!((f.mounting.rotation_centre_body_m - m.rotation_centre_body_m).norm() < 1e-9);
        assert!((f.yaw_offset_rad - 0.002).abs() < 1e-12);
        assert!((f.correction.range_scale - c.range_scale).abs() < 1e-10);
        assert!((f.correction.bearing_offset_rad - c.bearing_offset_rad).abs() < 1e-10);
        assert!(f.rms_m < 1e-9, "{f:?}");
        // Eq. 9 alone cannot absorb the scale: it leaves millimetres at the stations.
        let p = control_centre(&s, ControlFit::Offset).unwrap();
        assert_eq!(p.correction, VisionCorrection::default());
        assert!(p.rms_m > 5e-4, "{p:?}");
        let (rho, theta) = f.polar();
        assert!((rho - 2.83f64.hypot(0.12)).abs() < 1e-9);
        assert!((theta - (0.12f64).atan2(-2.83)).abs() < 1e-9);
    }

    #[test]
    fn stations_that_do_not_fix_the_unknowns_are_refused() {
        let m = Mounting::forward(2.8);
        let mut s = stations(&m, &VisionCorrection::default(), 0.0);
        // All at one distance and one heading: range scale and offset cannot be told apart.
        for st in &mut s {
            *st = s_first(st);
        }
        let e = control_centre(&s, ControlFit::Full).unwrap_err();
        assert!(e.to_string().contains("different distances"), "{e}");
        assert!(matches!(
            control_centre(&s[..3], ControlFit::Full),
            Err(CalibrationError::TooFew { need: 4, .. })
        ));
        let mut bad = stations(&m, &VisionCorrection::default(), 0.0);
        bad[3].truth_m[0] = f64::NAN;
        let e = control_centre(&bad, ControlFit::Offset).unwrap_err();
        assert_eq!(e.to_string(), "station 4 is not a number");
    }

    proptest::proptest! {
        /// Any numbers, sensible or not, give a result or an error, never a panic; a result
        /// is finite.
        #[test]
        fn any_input_is_solved_or_refused(
            v in proptest::collection::vec(-1e4f64..1e4, 0..80),
            specials in proptest::collection::vec(0usize..80, 0..3),
        ) {
            let mut v = v;
            for &k in &specials {
                if k < v.len() {
                    v[k] = [f64::NAN, f64::INFINITY, 0.0][k % 3];
                }
            }
            let balls: Vec<_> = v
                .chunks_exact(6)
                .map(|c| (Vector3::new(c[0], c[1], c[2]), Vector3::new(c[3], c[4], c[5])))
                .collect();
            if let Ok(p) = place_target(&balls) {
                proptest::prop_assert!(p.rms_m.is_finite());
            }
            let poses: Vec<Vec<Pose>> = v
                .chunks_exact(12)
                .map(|c| {
                    c.chunks_exact(6)
                        .map(|p| Pose {
                            r: Rotation3::new(Vector3::new(p[0], p[1], p[2]) * 1e-3),
                            t: Vector3::new(p[3], p[4], p[5]),
                        })
                        .collect()
                })
                .collect();
            if let Ok(f) = rotation_centre(&poses) {
                proptest::prop_assert!(f.rotation_centre_cam_m.iter().all(|x| x.is_finite()));
            }
            let stations: Vec<ControlStation> = v
                .chunks_exact(8)
                .map(|c| ControlStation {
                    rotation_centre_m: Vector2::new(c[0], c[1]),
                    yaw_rad: c[2],
                    target_m: Vector2::new(c[3], c[4]),
                    truth_m: Vector2::new(c[5], c[6]),
                    truth_yaw_rad: (c[7] > 0.0).then_some(c[7]),
                    cov_m2: (c[7] < -5e3).then(|| Matrix2::new(c[7], 0.0, 0.0, 1.0)),
                })
                .collect();
            for fit in [ControlFit::Offset, ControlFit::Full] {
                if let Ok(f) = control_centre(&stations, fit) {
                    proptest::prop_assert!(f.rms_m.is_finite() && f.correction.range_scale.is_finite());
                }
            }
        }
    }

    #[test]
    fn the_vibration_of_a_synthetic_sequence_is_recovered() {
        // 25 Hz for 200 s: white noise plus a Gauss–Markov process (τ 0.1 s) of equal
        // variance; vision reports only the white half.
        let mut state = 11u64;
        let mut gauss = || {
            // Sum of 12 uniforms: near enough to normal for a test of second moments.
            (0..12).map(|_| lcg(&mut state) * 0.5).sum::<f64>() / 1.0
        };
        let dt = 0.04;
        let phi = (-dt / 0.1f64).exp();
        let mut g = [0.0; 3];
        let sd = [1e-3, 0.5e-3, 1e-4];
        let samples: Vec<VisionSample> = (0..5000)
            .map(|i| {
                let mut p = Vector3::new(6.0, 1.0, 3.0);
                for j in 0..3 {
                    g[j] = phi * g[j] + (1.0 - phi * phi).sqrt() * gauss();
                    p[j] += sd[j] * std::f64::consts::FRAC_1_SQRT_2 * (gauss() + g[j]);
                }
                let cov = Matrix3::from_diagonal(&Vector3::from(sd.map(|s| s * s * 0.5)));
                VisionSample {
                    t_s: i as f64 * dt,
                    pose: p,
                    cov,
                }
            })
            .collect();
        let f = vibration(&samples).unwrap();
        assert!((f.interval_s - 0.04).abs() < 1e-9);
        let c = f.correlation;
        assert!((c.share - 0.5).abs() < 0.08, "{f:?}");
        assert!((c.tau_s - 0.1).abs() < 0.025, "{f:?}");
        // The spread beyond the white half is the correlated half.
        for (j, sd) in sd.iter().enumerate() {
            let want = sd * std::f64::consts::FRAC_1_SQRT_2;
            assert!((f.extra_sd[j] / want - 1.0).abs() < 0.15, "{j}: {f:?}");
        }
        // White noise alone has no correlation to speak of.
        let white: Vec<VisionSample> = samples
            .iter()
            .map(|s| VisionSample {
                pose: Vector3::new(6.0 + 1e-3 * gauss(), 1.0 + 1e-3 * gauss(), 3.0),
                ..*s
            })
            .collect();
        let w = vibration(&white).unwrap();
        assert!(w.correlation.share < 0.05, "{w:?}");
        assert!(matches!(
            vibration(&samples[..50]),
            Err(CalibrationError::TooFew { got: 50, .. })
        ));
        assert!(!f.poor_fit && f.outliers == 0 && f.fit_rms < 0.05, "{f:?}");
        // 1 % outliers (a wrong correspondence: 2–20 cm off) change nothing that matters.
        let mut dirty = samples.clone();
        for (k, s) in dirty.iter_mut().enumerate().filter(|(k, _)| k % 100 == 37) {
            let size = 0.02 + 0.18 * ((k * 7919) % 100) as f64 / 100.0;
            s.pose[0] += size;
            s.pose[1] -= 0.5 * size;
            s.pose[2] += 0.01;
        }
        let d = vibration(&dirty).unwrap();
        assert_eq!(d.outliers, 50, "{d:?}");
        assert!(!d.poor_fit, "{d:?}");
        assert!((d.correlation.share - c.share).abs() < 0.02, "{d:?}");
        assert!((d.correlation.tau_s - c.tau_s).abs() < 0.01, "{d:?}");
        for j in 0..3 {
            assert!(
                (d.extra_sd[j] / f.extra_sd[j] - 1.0).abs() < 0.05,
                "{j}: {d:?}"
            );
        }
        // A spread that is no Gauss–Markov process (alternating frames) is said to fit
        // poorly.
        let odd: Vec<VisionSample> = samples
            .iter()
            .enumerate()
            .map(|(i, s)| VisionSample {
                pose: Vector3::new(
                    6.0 + if i % 2 == 0 { 1e-3 } else { -1e-3 } + 1e-4 * gauss(),
                    1.0,
                    3.0,
                ),
                ..*s
            })
            .collect();
        assert!(vibration(&odd).unwrap().poor_fit);
    }

    fn s_first(s: &ControlStation) -> ControlStation {
        ControlStation {
            rotation_centre_m: Vector2::new(6.0, 0.0),
            yaw_rad: std::f64::consts::PI,
            target_m: Vector2::zeros(),
            truth_m: Vector2::new(8.8, 0.0),
            truth_yaw_rad: s.truth_yaw_rad,
            cov_m2: None,
        }
    }
}
