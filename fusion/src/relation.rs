//! The relation between two camera chains, estimated online (docs/fusion.md, "The relation
//! between the chains").
//!
//! Each chain's calibration leaves an error (docs/calibration.md): its rotation centre's place
//! and yaw zero put the control-centre pose it gives off by an offset fixed on the AGV, and its
//! lens's range scale `s` and bearing `λ` move the rotation centre by `s·r·u + λ·r·u⊥` (`r` its
//! distance from the target, `u` the direction from the target to it, `u⊥` that turned a
//! quarter turn), which depends on where the camera looks. One chain alone cannot tell any of it
//! from the truth. Two chains can tell their *disagreement*: wherever both cameras see a target
//! within one frame period, the difference of their poses (the motion between the two
//! exposures carried by the filter's own odometry) measures
//!
//! `y = d + s_b·r_b·u_b + λ_b·r_b·u⊥_b − s_f·r_f·u_f − λ_f·r_f·u⊥_f` (AGV frame),
//!
//! with `d = b_back − b_front` the difference of the fixed offsets. A seven-state Kalman filter
//! of `(d, s_f, s_b, λ_f, λ_b)` learns it: the range scales and bearings separately, as the two
//! cameras see their targets from different distances and directions, and the fixed offsets only
//! as their difference. Each frame then goes to the fusion with its own chain's range scale and
//! bearing taken out, and moved half of `d` towards the other chain: the chains agree, and
//! their common fixed error is the mean of the two calibrations' (both calibrated alike, so
//! neither is the better reference). What both chains share cannot be seen this way and is not
//! estimated.

use crate::node::Sight;
use crate::sr_cdkf::wrap;
use nalgebra::{Matrix3, Rotation2, SMatrix, SVector, Vector2, Vector3};

/// The relation filter's state: `d` (x, y m; yaw rad), `s_f`, `s_b`, `λ_f` (rad), `λ_b`.
const N: usize = 7;
type State = SVector<f64, N>;
type Cov = SMatrix<f64, N, N>;

/// How the relation is modelled: what the station calibration and the lens leave, and how
/// fast the fixed part may change. [`RelationModel::default`] documents its values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelationModel {
    /// σ of the fixed offsets' difference `d` before any pair is seen, m (per axis of the
    /// AGV's frame). 0 (with `prior_sd_rad` 0) turns the online relation off: the
    /// calibrations are taken at their word.
    pub prior_sd_m: f64,
    /// σ of its yaw component, rad.
    pub prior_sd_rad: f64,
    /// σ of each chain's range-scale error before any pair, relative.
    pub range_scale_sd: f64,
    /// σ of each chain's bearing error before any pair, rad.
    pub bearing_sd_rad: f64,
    /// How fast `d`'s position part may change, m/√s.
    pub walk_m_per_sqrt_s: f64,
    /// How fast its yaw part may change, rad/√s.
    pub walk_rad_per_sqrt_s: f64,
    /// A pair is two frames, one of each camera, at most this far apart in exposure time, s.
    pub pair_within_s: f64,
    /// χ² (3 dof) beyond which a pair is an outlier and not taken (16.27: 99.9 %).
    pub gate_chi2: f64,
}

impl Default for RelationModel {
    /// - `d`'s prior 1 mm and 0.01°: the simulated station procedure leaves the two chains'
    ///   rotation centres 0.15–1.29 mm and their yaws under 0.002° apart (`chain_relation` of
    ///   `agvloc sim --cameras 2 --json`, seeds 1, 2, 3, 10; docs/calibration.md §5);
    /// - range scale 200 ppm and bearing 80 µrad: a lens's focal length 0.02 % and principal
    ///   point 0.3 px (of 3826 px) off its lab calibration, what the station fit starts from and
    ///   should never be worse than (docs/calibration.md §3);
    /// - `d` walks 0.01 mm/√s and 1 µrad/√s: a mount that settles or warms, about 0.6 mm and
    ///   0.003° over an hour; the lens's terms do not walk (a focal length moves ~1 ppm/K);
    /// - pairs within 50 ms: the frames of two 25 Hz cameras are at most half a period (20 ms)
    ///   apart, plus their jitter.
    fn default() -> Self {
        Self::with_prior(DEFAULT_PRIOR_SD[0], DEFAULT_PRIOR_SD[1])
    }
}

/// The default prior σ of `d`, [mm, degrees] (see [`RelationModel::default`]).
pub const DEFAULT_PRIOR_SD: [f64; 2] = [1.0, 0.01];

impl RelationModel {
    /// The model with the prior σ of `d`, `mm` (position, per axis) and `deg` (yaw), as an
    /// integrator writes them (`[fusion.back] relation_sd`, `--back-relation-sd`, which check
    /// them); 0, 0 turns it off, and so does either one not above 0.
    pub fn with_prior(mm: f64, deg: f64) -> Self {
        Self {
            prior_sd_m: mm * 1e-3,
            prior_sd_rad: deg.to_radians(),
            range_scale_sd: 200e-6,
            bearing_sd_rad: 80e-6,
            walk_m_per_sqrt_s: 1e-5,
            walk_rad_per_sqrt_s: 1e-6,
            pair_within_s: 0.05,
            gate_chi2: 16.27,
        }
    }

    /// Whether the relation is estimated at all.
    pub fn enabled(&self) -> bool {
        self.prior_sd_m > 0.0 && self.prior_sd_rad > 0.0
    }

    /// Whether every value is one the filter can use (finite, not negative, a positive pair
    /// window and gate).
    pub fn is_valid(&self) -> bool {
        let all = [
            self.prior_sd_m,
            self.prior_sd_rad,
            self.range_scale_sd,
            self.bearing_sd_rad,
            self.walk_m_per_sqrt_s,
            self.walk_rad_per_sqrt_s,
            self.pair_within_s,
            self.gate_chi2,
        ];
        all.iter().all(|v| v.is_finite() && *v >= 0.0)
            && self.pair_within_s > 0.0
            && self.gate_chi2 > 0.0
    }
}

/// What the relation filter knows now.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RelationEstimate {
    /// `d`: the back chain's fixed offset minus the front one's, in the AGV's frame: x
    /// forward, y left, m, and yaw, rad.
    pub d: Vector3<f64>,
    /// Its standard deviations.
    pub sd: Vector3<f64>,
    /// Each chain's (front, back) range-scale error, relative, and its σ.
    pub range_scale: [(f64, f64); 2],
    /// Each chain's bearing error, rad, and its σ.
    pub bearing_rad: [(f64, f64); 2],
    /// Pairs taken.
    pub pairs: u64,
    /// Pairs refused by the gate.
    pub rejected: u64,
}

/// The rotation taking the AGV's frame at yaw `yaw` to the world, on (x, y), yaw unchanged.
fn to_world(yaw: f64) -> Matrix3<f64> {
    let r = Rotation2::new(yaw);
    let mut j = Matrix3::identity();
    j.fixed_view_mut::<2, 2>(0, 0).copy_from(r.matrix());
    j
}

/// Beyond this distance from its target a sight is no sight a camera could have (a pose far
/// outside the hall): its frame carries no lens terms, m.
const MAX_SIGHT_M: f64 = 1000.0;

/// How a chain's range scale and bearing move its rotation centre seen from `sight` (world
/// frame): the columns `r·u` and `r·u⊥`. Zero without a sight (or one beyond [`MAX_SIGHT_M`]).
fn lens_columns(sight: Option<Sight>) -> [Vector2<f64>; 2] {
    let usable =
        |s: &Sight| (0.0..=MAX_SIGHT_M).contains(&s.distance_m) && s.bearing_rad.is_finite();
    match sight.filter(usable) {
        Some(s) => {
            let (sn, cs) = s.bearing_rad.sin_cos();
            let u = Vector2::new(cs, sn) * s.distance_m;
            [u, Vector2::new(-u[1], u[0])]
        }
        None => [Vector2::zeros(); 2],
    }
}

/// One camera's frame as vision gives it: the rotation centre's pose (world), its covariance
/// (with the mount's vibration and the correlation factor), and where it was seen from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// The rotation centre's pose, world.
    pub pose: Vector3<f64>,
    /// Its covariance.
    pub cov: Matrix3<f64>,
    /// Its sight of the target, if the node knows where the target stands.
    pub sight: Option<Sight>,
}

/// The relation filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChainRelation {
    model: RelationModel,
    /// Each chain's rotation centre on the AGV as calibrated (front, back), m.
    centres_m: [Vector2<f64>; 2],
    x: State,
    p: Cov,
    t_ns: Option<u64>,
    pairs: u64,
    rejected: u64,
}

impl ChainRelation {
    /// The relation before any pair: zero, with the model's prior; the front and back
    /// chains' rotation centres on the AGV (their calibrations), m.
    pub fn new(model: RelationModel, front_m: Vector2<f64>, back_m: Vector2<f64>) -> Self {
        let (m, r) = (model.prior_sd_m, model.prior_sd_rad);
        let (s, l) = (model.range_scale_sd, model.bearing_sd_rad);
        let prior = State::from([m, m, r, s, s, l, l]);
        Self {
            model,
            centres_m: [front_m, back_m],
            x: State::zeros(),
            p: Cov::from_diagonal(&prior.component_mul(&prior)),
            t_ns: None,
            pairs: 0,
            rejected: 0,
        }
    }

    /// The model.
    pub fn model(&self) -> RelationModel {
        self.model
    }

    /// The estimate now.
    pub fn estimate(&self) -> RelationEstimate {
        let sd = |i: usize| self.p[(i, i)].max(0.0).sqrt();
        RelationEstimate {
            d: self.x.fixed_rows::<3>(0).into_owned(),
            sd: Vector3::new(sd(0), sd(1), sd(2)),
            range_scale: [(self.x[3], sd(3)), (self.x[4], sd(4))],
            bearing_rad: [(self.x[5], sd(5)), (self.x[6], sd(6))],
            pairs: self.pairs,
            rejected: self.rejected,
        }
    }

    /// What a pair measures, `y` (AGV frame), how it depends on the state (`H`), and its
    /// noise. Both control centres are carried from their rotation centres with one yaw, the
    /// mean of the two frames' own: what differs between the chains' yaw zeros is then in
    /// `y`'s yaw alone, and a yaw error common to both frames moves both control centres alike
    /// but for the 5.7 m between the rotation centres, which its variance covers. (The filter's
    /// yaw would be less noisy, but its own error, slow and not zero-mean over a pass, would
    /// enter every pair through those 5.7 m.)
    pub fn measure(
        &self,
        front: &Frame,
        back: &Frame,
        motion: &Vector3<f64>,
    ) -> Option<(Vector3<f64>, SMatrix<f64, 3, N>, Matrix3<f64>)> {
        // One yaw for both chains: the mean of the two frames' own (carried to each exposure).
        let dyaw = wrap(back.pose[2] - front.pose[2] - motion[2]);
        let yaw_f = wrap(front.pose[2] + dyaw / 2.0);
        let yaw_b = yaw_f + motion[2];
        let [rf, rb] = self.centres_m;
        let cc_f = front.pose.fixed_rows::<2>(0) - Rotation2::new(yaw_f) * rf;
        let cc_b = back.pose.fixed_rows::<2>(0) - Rotation2::new(yaw_b) * rb;
        let body = Rotation2::new(-yaw_f);
        let xy = body * (cc_b - cc_f - motion.fixed_rows::<2>(0));
        let y = Vector3::new(xy[0], xy[1], dyaw);
        let mut h = SMatrix::<f64, 3, N>::zeros();
        h.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&Matrix3::identity());
        let [uf, nf] = lens_columns(front.sight);
        let [ub, nb] = lens_columns(back.sight);
        for (col, v) in [
            (3, -(body * uf)),
            (4, body * ub),
            (5, -(body * nf)),
            (6, body * nb),
        ] {
            h[(0, col)] = v[0];
            h[(1, col)] = v[1];
        }
        let j = to_world(yaw_f).transpose();
        let mut r = j * (front.cov + back.cov) * j.transpose();
        let g = rb - rf;
        let lever = Vector2::new(g[1], -g[0]);
        // The mean yaw's error turns the 5.7 m between the rotation centres; it is independent
        // of the yaw difference (the mean and the difference of two equal errors are).
        let yaw_var = (front.cov[(2, 2)] + back.cov[(2, 2)]) / 4.0;
        let lever = lever * lever.transpose() * yaw_var;
        let xy = r.fixed_view::<2, 2>(0, 0) + lever;
        r.fixed_view_mut::<2, 2>(0, 0).copy_from(&xy);
        // A pair of frames whose covariances are no covariances (not finite, not positive
        // definite: device data) measures nothing.
        let finite = y
            .iter()
            .chain(h.iter())
            .chain(r.iter())
            .all(|v| v.is_finite());
        (finite && r.cholesky().is_some()).then_some((y, h, r))
    }

    /// Takes a pair at message time `t_ns`: the front and back cameras' frames and the
    /// filter's motion from the front one's exposure to the back one's. Returns whether it was
    /// taken (finite, and not gated out).
    pub fn update(
        &mut self,
        t_ns: u64,
        front: &Frame,
        back: &Frame,
        motion: &Vector3<f64>,
    ) -> bool {
        let Some((y, h, r)) = self.measure(front, back, motion) else {
            return false;
        };
        // The walk of `d` since the last pair (none before the first).
        let dt = self
            .t_ns
            .map_or(0.0, |t| t_ns.saturating_sub(t) as f64 * 1e-9);
        let (w, wr) = (self.model.walk_m_per_sqrt_s, self.model.walk_rad_per_sqrt_s);
        let mut p = self.p;
        for (i, q) in [w * w, w * w, wr * wr].into_iter().enumerate() {
            p[(i, i)] += q * dt;
        }
        let innovation = y - h * self.x;
        let Some(chol) = (h * p * h.transpose() + r).cholesky() else {
            return false;
        };
        self.t_ns = Some(self.t_ns.map_or(t_ns, |t| t.max(t_ns)));
        self.p = p;
        let m2 = innovation.dot(&chol.solve(&innovation));
        if !(m2.is_finite() && m2 <= self.model.gate_chi2) {
            self.rejected += 1;
            return false;
        }
        // K = P·Hᵀ·S⁻¹; the Joseph form keeps P symmetric positive definite.
        let k = chol.solve(&(h * p)).transpose();
        self.x += k * innovation;
        let i_kh = Cov::identity() - k * h;
        self.p = i_kh * p * i_kh.transpose() + k * r * k.transpose();
        self.pairs += 1;
        true
    }

    /// Camera `camera`'s pose `pose` (control centre, world), seen from `sight`, with its
    /// chain's estimated range scale and bearing taken out and moved by its share of `d` (the
    /// front one, 0, half of it towards the back one; the back one, 1, half towards the
    /// front); its covariance as it is. Other cameras are returned as they are.
    pub fn correct(
        &self,
        camera: u8,
        pose: &Vector3<f64>,
        cov: &Matrix3<f64>,
        sight: Option<Sight>,
    ) -> (Vector3<f64>, Matrix3<f64>) {
        let (share, lens) = match camera {
            0 => (0.5, [3, 5]),
            1 => (-0.5, [4, 6]),
            _ => return (*pose, *cov),
        };
        // The correction is A·x: the share of d turned to the world, minus the lens's terms.
        let mut a = SMatrix::<f64, 3, N>::zeros();
        a.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(to_world(pose[2]) * share));
        let [u, n] = lens_columns(sight);
        for (col, v) in [(lens[0], u), (lens[1], n)] {
            a[(0, col)] = -v[0];
            a[(1, col)] = -v[1];
        }
        // The covariance is left as it is: like the calibration it refines, the correction is
        // taken at its word. Its uncertainty is a bias fixed over many frames, which added to
        // each frame as independent noise would weigh a camera down for something averaging
        // cannot remove, and for ever where the geometry never tells the lenses apart (a back
        // camera configured but dead would leave the front one weighed down).
        (pose + a * self.x, *cov)
    }
}

#[cfg(test)]
/// A deterministic white noise of σ 1, one draw per (i, k).
pub(crate) fn test_noise(i: u64, k: u64) -> f64 {
    crate::gauss::Gauss(i.wrapping_mul(1_000_003).wrapping_add(k)).normal()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noise(i: u64, k: u64) -> f64 {
        test_noise(i, k)
    }

    /// Where a chain with rotation centre `r` (body, as built) sees its rotation centre when
    /// the control centre is at `cc`: moved by its range scale `s` and bearing `l` from the
    /// target at `target`, with its yaw zero off by `yaw`, and the sight it reports.
    fn seen(
        cc: &Vector3<f64>,
        r: Vector2<f64>,
        target: Vector2<f64>,
        (s, l, yaw): (f64, f64, f64),
    ) -> (Vector3<f64>, Sight) {
        let rc = cc.fixed_rows::<2>(0) + Rotation2::new(cc[2]) * r;
        let v = rc - target;
        let moved = target + v * (1.0 + s) + Vector2::new(-v[1], v[0]) * l;
        let sight = Sight {
            distance_m: v.norm(),
            view_rad: 0.0,
            bearing_rad: v[1].atan2(v[0]),
        };
        (Vector3::new(moved[0], moved[1], cc[2] + yaw), sight)
    }

    /// Two chains whose calibrations are off (rotation centres by mm, range scales by
    /// 150–250 ppm, bearings by 60 µrad), the AGV driving circles 9–11 m from two targets,
    /// frames 20 ms apart with white noise of 1.5 mm / 0.02°. Seen from a nearly fixed
    /// direction, the four lens terms move the chains along two world directions only: what
    /// shows is their sum, and the mounts' difference (fixed on the turning AGV) apart from it.
    /// Each estimate is within 3 σ of the truth (σ near the prior where the geometry cannot
    /// tell the terms apart), the corrected chains agree to a fraction of what they disagreed
    /// by, and without the lens terms the mounts' difference, the back platform's 0.2 mrad
    /// included, is found to 0.1 mm and 20 µrad.
    #[test]
    fn pairs_of_a_driving_agv_make_the_two_chains_agree() {
        let built = [Vector2::new(2.83, 0.0), Vector2::new(-2.83, 0.0)];
        let e = [Vector2::new(0.4e-3, -0.3e-3), Vector2::new(-0.9e-3, 0.8e-3)];
        let calibrated = [built[0] + e[0], built[1] + e[1]];
        let targets = [Vector2::new(0.0, 9.0), Vector2::new(-11.0, 0.0)];
        let (sd, sdr) = (1.5e-3, 0.02f64.to_radians());
        let cov = Matrix3::from_diagonal(&Vector3::new(sd * sd, sd * sd, sdr * sdr));
        // Control-centre poses as each chain gives them (its calibrated rotation centre).
        let cc = |rc: &Vector3<f64>, c: usize| {
            let o = Rotation2::new(rc[2]) * calibrated[c];
            Vector3::new(rc[0] - o[0], rc[1] - o[1], rc[2])
        };
        let at = |k: f64| {
            let a = k * 0.004;
            Vector3::new(3.0 * a.cos(), 3.0 * a.sin(), a + 1.0)
        };
        let run = |lens: [(f64, f64, f64); 2], model: RelationModel| {
            let mut rel = ChainRelation::new(model, calibrated[0], calibrated[1]);
            for i in 0..3000u64 {
                let (pf, pb) = (at(i as f64), at(i as f64 + 0.5));
                let n = |k| {
                    Vector3::new(
                        noise(i, k) * sd,
                        noise(i, k + 1) * sd,
                        noise(i, k + 2) * sdr,
                    )
                };
                let (f, sf) = seen(&pf, built[0], targets[0], lens[0]);
                let (b, sb) = seen(&pb, built[1], targets[1], lens[1]);
                let front = Frame {
                    pose: f + n(0),
                    cov,
                    sight: Some(sf),
                };
                let back = Frame {
                    pose: b + n(3),
                    cov,
                    sight: Some(sb),
                };
                let mut motion = pb - pf;
                motion[2] = wrap(motion[2]);
                rel.update(i * 40_000_000 + 20_000_000, &front, &back, &motion);
            }
            rel
        };
        let within = |got: f64, want: f64, sd: f64, what: &str| {
            assert!(
                (got - want).abs() < 3.0 * sd,
                "{what}: {got} against {want} ± {sd}"
            );
        };
        // A rotation centre fitted `e` too far out puts the control centre `e` short.
        // The back platform's zero 0.2 mrad off: its yaw, and through the 2.83 m from its
        // rotation centre to the control centre, its position too (a quarter turn J of r·δ).
        let yaw = [0.0, 2e-4];
        let lever = |c: usize| {
            let v = built[c] * yaw[c];
            Vector2::new(-v[1], v[0])
        };
        let want_xy = -(e[1] - e[0]) - (lever(1) - lever(0));
        let want = Vector3::new(want_xy[0], want_xy[1], yaw[1] - yaw[0]);

        let lens = [(150e-6, 60e-6, yaw[0]), (-250e-6, -60e-6, yaw[1])];
        let rel = run(lens, RelationModel::default());
        let est = rel.estimate();
        // The gate at 99.9 % refuses about 3 of 3000 pairs of Gaussian noise.
        assert_eq!(est.pairs + est.rejected, 3000);
        assert!(est.rejected <= 12, "{}", est.rejected);
        for (c, (s, l, _)) in lens.iter().enumerate() {
            within(
                est.range_scale[c].0,
                *s,
                est.range_scale[c].1,
                "range scale",
            );
            within(est.bearing_rad[c].0, *l, est.bearing_rad[c].1, "bearing");
        }
        within(est.d[0], want[0], est.sd[0], "d x");
        within(est.d[1], want[1], est.sd[1], "d y");
        // Noise-free frames at a last pose: corrected, the chains agree.
        let (pf, pb) = (at(3000.0), at(3000.5));
        let (f, sf) = seen(&pf, built[0], targets[0], lens[0]);
        let (b, sb) = seen(&pb, built[1], targets[1], lens[1]);
        let (fc, bc) = (cc(&f, 0), cc(&b, 1));
        let gap = |f: Vector3<f64>, b: Vector3<f64>| (b - f - (pb - pf)).fixed_rows::<2>(0).norm();
        let raw = gap(fc, bc);
        let corrected = gap(
            rel.correct(0, &fc, &cov, Some(sf)).0,
            rel.correct(1, &bc, &cov, Some(sb)).0,
        );
        assert!(
            raw > 1e-3 && corrected < 0.25 * raw,
            "corrected {corrected} against {raw}"
        );

        // The mounts alone, the lenses known exact.
        let exact = RelationModel {
            range_scale_sd: 1e-9,
            bearing_sd_rad: 1e-9,
            ..RelationModel::default()
        };
        let est = run([(0.0, 0.0, yaw[0]), (0.0, 0.0, yaw[1])], exact).estimate();
        for k in 0..3 {
            within(est.d[k], want[k], est.sd[k], "d");
        }
        assert!(est.sd[0] < 0.1e-3 && est.sd[1] < 0.1e-3, "{:?}", est.sd);
        assert!(est.sd[2] < 2e-5, "{:?}", est.sd);
    }

    #[test]
    fn an_outlying_pair_is_refused_and_bad_numbers_are_not_taken() {
        let (rf, rb) = (Vector2::new(2.83, 0.0), Vector2::new(-2.83, 0.0));
        let mut rel = ChainRelation::new(RelationModel::default(), rf, rb);
        let cov = Matrix3::identity() * 1e-6;
        let p = Vector3::new(1.0, 2.0, 0.3);
        let frame = |pose| Frame {
            pose,
            cov,
            sight: None,
        };
        // The back rotation centre where a rotation centre 5.66 m behind the front one is, 5 cm
        // off: far beyond the prior.
        let behind = |off: f64| {
            let o = Rotation2::new(p[2]) * (rb - rf);
            Vector3::new(p[0] + o[0] + off, p[1] + o[1], p[2])
        };
        assert!(rel.update(1, &frame(p), &frame(behind(0.0)), &Vector3::zeros()));
        assert!(!rel.update(2, &frame(p), &frame(behind(0.05)), &Vector3::zeros()));
        assert_eq!(rel.estimate().rejected, 1);
        let nan = Vector3::new(f64::NAN, 0.0, 0.0);
        assert!(!rel.update(3, &frame(p), &frame(nan), &Vector3::zeros()));
        let far = Sight {
            distance_m: f64::INFINITY,
            view_rad: 0.0,
            bearing_rad: 0.0,
        };
        // A sight that is no sight (infinitely or absurdly far) leaves the lens's terms out.
        let with = Frame {
            sight: Some(far),
            ..frame(p)
        };
        assert!(rel.update(4, &with, &frame(behind(0.0)), &Vector3::zeros()));
        assert_eq!(rel.estimate().pairs, 2);
        assert!(rel.estimate().d.iter().all(|v| v.is_finite()));
        // Another camera is returned as it is.
        assert_eq!(rel.correct(2, &p, &cov, None), (p, cov));
        // Before any pair, the correction moves nothing and leaves the covariance as it is.
        let fresh = ChainRelation::new(RelationModel::default(), rf, rb);
        assert_eq!(fresh.correct(1, &p, &cov, None), (p, cov));
        // A frame whose covariance is no covariance makes no pair.
        let bad = Frame {
            cov: Matrix3::from_diagonal(&Vector3::new(-1.0, 1e-6, 1e-6)),
            ..frame(p)
        };
        let before = rel.estimate();
        assert!(!rel.update(5, &bad, &bad, &Vector3::zeros()));
        assert_eq!(rel.estimate(), before);
    }

    #[test]
    fn the_model_refuses_what_it_cannot_use() {
        assert!(RelationModel::default().is_valid());
        assert!(RelationModel::default().enabled());
        assert!(!RelationModel::with_prior(0.0, 0.0).enabled());
        assert!(RelationModel::with_prior(0.0, 0.0).is_valid());
        for bad in [f64::NAN, f64::INFINITY, -1.0] {
            let m = RelationModel {
                walk_m_per_sqrt_s: bad,
                ..RelationModel::default()
            };
            assert!(!m.is_valid(), "{bad}");
        }
    }
}
