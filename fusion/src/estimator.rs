//! The estimator around the SR-CDKF (docs/design.md §3.11–3.12): odometry and IMU drive the prediction,
//! vision poses correct it at the time of their exposure, however late they arrive.
//!
//! Every input is an event with its own time. Events are kept in time order for a history of
//! `history_s` seconds, each with the filter state after it. An event older than the newest
//! (a vision result 0.1–0.2 s after its exposure, a reordered message) is inserted at its
//! time and everything after it is replayed, so the estimate is what it would have been had
//! the event arrived on time. Duplicates are ignored; events older than the history are
//! refused. All of it counted.

use crate::kinematics::Twist;
use crate::motion::propagate;
use crate::sr_cdkf::{wrap, FilterError, SrCdkf};
use nalgebra::{Matrix2, Matrix3, Matrix4, Vector3, Vector4};

/// The filter's state: the control centre `[x, y, θ]` and the odometry's scale error `k`
/// (the wheels report `1/(1+k)` of the true speed: tyre wear, load, pressure).
type Filter = SrCdkf<4>;

/// How the odometry's scale is estimated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScaleModel {
    /// Estimate it (false: the odometry's speeds are taken at their word).
    pub estimate: bool,
    /// Its standard deviation before vision has seen the AGV move, relative: the documented
    /// range of tyre-scale errors (wear, load, pressure: about ±3 %).
    pub initial_sd: f64,
    /// How fast it may change, relative per √s (load and temperature change slowly).
    pub walk_per_sqrt_s: f64,
}

impl Default for ScaleModel {
    fn default() -> Self {
        Self {
            estimate: true,
            initial_sd: 0.03,
            walk_per_sqrt_s: 1e-4,
        }
    }
}

/// Settings of the estimator. Every default is a value an installation knows without
/// measuring anything about this AGV (a datasheet, the odometry's own covariance, a documented
/// range) or measures with `agvloc calibrate`; `docs/fusion.md` lists where each comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimatorConfig {
    /// Process noise not modelled elsewhere: standard deviation per √second of x, y (m) and
    /// yaw (rad), added to what the twist's own covariance and the gyro's noise say. The
    /// default covers the steering encoders' unknown offsets (0.05° per wheel turns the
    /// velocity by up to ~1 mrad: 0.3 mm/s at 0.3 m/s) and the midpoint integration: 0.5 mm/√s
    /// and 0.1 mrad/√s.
    pub process_sd_per_sqrt_s: [f64; 3],
    /// The gyro's angle random walk, rad/√s (its noise density; Xsens MTi-630 datasheet:
    /// 0.007 °/s/√Hz).
    pub gyro_noise_density: f64,
    /// Twist covariance factor while the odometry flags slip (or a bad wheel): its speeds are
    /// then worth less than their residual says.
    pub slip_inflation: f64,
    /// The odometry's scale as a state.
    pub scale: ScaleModel,
    /// How long events are kept for late measurements, seconds (≥ the largest vision lag).
    pub history_s: f64,
    /// Squared Mahalanobis distance beyond which a vision pose is rejected (χ², 3 dof:
    /// 16.27 = 99.9 %).
    pub gate_chi2: f64,
    /// A vision fix younger than this keeps the state `tracking`, seconds.
    pub tracking_s: f64,
    /// Without a vision fix for longer, the state is `lost`, seconds (docs/design.md §3.12: 5 s).
    pub lost_after_s: f64,
    /// A position standard deviation above this makes the state `lost`, m.
    pub lost_position_sd_m: f64,
    /// The IMU's yaw rate replaces the odometry's if it is younger than this, seconds.
    pub imu_fresh_s: f64,
    /// Time constant of the IMU bias estimate, seconds (0: no bias estimate). While the
    /// odometry reports standstill (all wheels exactly still), the IMU's yaw rate is its bias;
    /// the estimate follows it with this time constant and is subtracted from every rate.
    pub imu_bias_tau_s: f64,
    /// Frames that must agree with each other before the filter starts from them (one wrong
    /// first frame would otherwise be the filter's truth).
    pub init_frames: u32,
    /// Re-initialisation (no lock-out): when vision frames have been rejected by the gate for
    /// this long, seconds, every one of them agreeing with the one before (within the gate,
    /// carried by the odometry), and they are at least [`reinit_frames`](Self::reinit_frames),
    /// vision is right and the filter wrong: it starts again from the newest.
    pub reinit_after_s: f64,
    /// See [`reinit_after_s`](Self::reinit_after_s).
    pub reinit_frames: u32,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        Self {
            process_sd_per_sqrt_s: [0.0005, 0.0005, 0.0001],
            gyro_noise_density: 0.007f64.to_radians(),
            slip_inflation: 25.0,
            scale: ScaleModel::default(),
            history_s: 2.0,
            gate_chi2: 16.27,
            tracking_s: 1.0,
            lost_after_s: 5.0,
            lost_position_sd_m: 0.05,
            imu_fresh_s: 0.1,
            imu_bias_tau_s: 2.0,
            init_frames: 3,
            reinit_after_s: 1.0,
            reinit_frames: 5,
        }
    }
}

/// Validity of the output (docs/design.md §3.12).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Validity {
    /// No vision fix yet.
    Initialising,
    /// Vision fixes arrive and are used.
    Tracking,
    /// No recent vision: predicted from odometry and IMU.
    DeadReckoning,
    /// Not to be used: too long without vision, or too uncertain.
    Lost,
}

impl Validity {
    /// Whether the pose may be used for control.
    pub fn is_valid(self) -> bool {
        matches!(self, Validity::Tracking | Validity::DeadReckoning)
    }
}

/// A body twist from the odometry with what the odometry says of its quality.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Odometry {
    /// The twist.
    pub twist: Twist,
    /// Covariance of (vx, vy, ω) the odometry reports, SI units squared (zero: exact).
    pub cov: Matrix3<f64>,
    /// The interval the twist is a mean over (the telegram's cycle), s. Its error is the same
    /// over the whole interval, so it moves the pose by `cov·interval²` per interval.
    pub interval_s: f64,
    /// The odometry flags slip or a bad wheel.
    pub slip: bool,
}

impl Odometry {
    /// A twist taken as exact (no noise of its own beyond the configured floor).
    pub fn exact(twist: Twist) -> Self {
        Self {
            twist,
            ..Self::default()
        }
    }
}

/// An input of the estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Input {
    /// The body twist from four-wheel-steering odometry.
    Twist(Odometry),
    /// The IMU's yaw rate, rad/s.
    YawRate(f64),
    /// A vision pose of the control centre `[x, y, θ]` with its covariance.
    Vision {
        /// The pose.
        pose: Vector3<f64>,
        /// Its covariance.
        cov: Matrix3<f64>,
    },
    /// The control centre is here (an operator or the PLC says so, e.g. from a laser tracker):
    /// the filter starts again from this pose and covariance. It is not a vision fix: the
    /// estimate is dead reckoning from it until vision confirms it.
    SetPose {
        /// The pose.
        pose: Vector3<f64>,
        /// Its covariance.
        cov: Matrix3<f64>,
    },
}

/// Counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EstimatorStats {
    /// Events applied.
    pub events: u64,
    /// Events that arrived after a later one and were inserted in the past.
    pub late: u64,
    /// Exact duplicates ignored.
    pub duplicates: u64,
    /// Events older than the history, refused.
    pub too_old: u64,
    /// Vision poses rejected by the gate.
    pub rejected: u64,
    /// Vision poses with an unusable covariance.
    pub bad_vision: u64,
    /// Times the filter started again from vision that had been rejected consistently.
    pub reinitialisations: u64,
}

/// The estimate at a moment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Its time, ns.
    pub t_ns: u64,
    /// Pose `[x, y, θ]`.
    pub pose: Vector3<f64>,
    /// Covariance of the pose.
    pub cov: Matrix3<f64>,
    /// The body twist in use (as the odometry reported it).
    pub twist: Twist,
    /// Validity.
    pub validity: Validity,
    /// Age of the last vision fix used, ns (`None`: none yet).
    pub age_of_last_fix_ns: Option<u64>,
    /// The IMU yaw-rate bias estimate, rad/s.
    pub imu_bias_radps: f64,
    /// The odometry's estimated scale error `k` (true speed = (1 + k) × reported) and its
    /// standard deviation.
    pub odometry_scale: (f64, f64),
}

/// Frames rejected in a row that agree with each other: the case for re-initialising.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Candidate {
    pose: Vector3<f64>,
    cov: Matrix3<f64>,
    since_ns: u64,
    frames: u32,
}

#[derive(Debug, Clone, Copy)]
struct Snapshot {
    filter: Option<Filter>,
    t_ns: u64,
    odometry: Odometry,
    imu_rate: Option<(u64, f64)>,
    imu_bias: f64,
    last_fix_ns: Option<u64>,
    candidate: Option<Candidate>,
    /// Counters of what happened up to here (a replayed history counts each event once).
    rejected: u64,
    bad_vision: u64,
    reinitialisations: u64,
}

/// The estimator.
#[derive(Debug, Clone)]
pub struct Estimator {
    config: EstimatorConfig,
    events: Vec<(u64, Input)>,
    after: Vec<Snapshot>,
    base: Snapshot,
    stats: EstimatorStats,
}

/// Whether `a` (with covariance `ca`) and `b` (`cb`) may be the same pose under `gate`.
fn agree(
    a: &Vector3<f64>,
    ca: &Matrix3<f64>,
    b: &Vector3<f64>,
    cb: &Matrix3<f64>,
    gate: f64,
) -> bool {
    let mut d = a - b;
    d[2] = wrap(d[2]);
    match (ca + cb).cholesky() {
        Some(c) => {
            let m2 = d.dot(&c.solve(&d));
            m2.is_finite() && m2 <= gate
        }
        None => false,
    }
}

impl Estimator {
    /// An estimator with no estimate yet.
    pub fn new(config: EstimatorConfig) -> Self {
        Self {
            config,
            events: Vec::new(),
            after: Vec::new(),
            base: Snapshot {
                filter: None,
                t_ns: 0,
                odometry: Odometry::default(),
                imu_rate: None,
                imu_bias: 0.0,
                last_fix_ns: None,
                candidate: None,
                rejected: 0,
                bad_vision: 0,
                reinitialisations: 0,
            },
            stats: EstimatorStats::default(),
        }
    }

    /// The counters.
    pub fn stats(&self) -> EstimatorStats {
        let n = self.newest();
        EstimatorStats {
            rejected: n.rejected,
            bad_vision: n.bad_vision,
            reinitialisations: n.reinitialisations,
            ..self.stats
        }
    }

    fn newest(&self) -> &Snapshot {
        self.after.last().unwrap_or(&self.base)
    }

    /// A filter at `pose` (covariance `cov`) with the scale state `(k, sd)`.
    fn start(&self, pose: &Vector3<f64>, cov: &Matrix3<f64>, scale: (f64, f64)) -> Option<Filter> {
        let sd = if self.config.scale.estimate {
            scale.1.max(1e-9)
        } else {
            1e-9
        };
        let mut p = Matrix4::zeros();
        p.fixed_view_mut::<3, 3>(0, 0).copy_from(cov);
        p[(3, 3)] = sd * sd;
        let s = p.cholesky()?.l();
        let k = if self.config.scale.estimate {
            scale.0
        } else {
            0.0
        };
        Some(SrCdkf::new(
            Vector4::new(pose[0], pose[1], pose[2], k),
            s,
            [false, false, true, false],
        ))
    }

    fn initial_scale(&self) -> (f64, f64) {
        (0.0, self.config.scale.initial_sd)
    }

    fn predict_to(&self, s: &mut Snapshot, t_ns: u64) -> Result<(), FilterError> {
        let dt = t_ns.saturating_sub(s.t_ns) as f64 * 1e-9;
        s.t_ns = s.t_ns.max(t_ns);
        if dt <= 0.0 {
            return Ok(());
        }
        let c = &self.config;
        let odo = s.odometry;
        let imu = s
            .imu_rate
            .filter(|(t_imu, _)| (t_ns.saturating_sub(*t_imu) as f64) * 1e-9 <= c.imu_fresh_s)
            .map(|(_, w)| w - s.imu_bias);
        let moving = |k: f64| {
            let scale = 1.0 + k;
            Twist {
                vx_mps: odo.twist.vx_mps * scale,
                vy_mps: odo.twist.vy_mps * scale,
                omega_radps: imu.unwrap_or(odo.twist.omega_radps * scale),
            }
        };
        if let Some(cand) = s.candidate.as_mut() {
            let k = s.filter.map_or(0.0, |f| f.x[3]);
            cand.pose = propagate(&cand.pose, &moving(k), dt, &Vector3::zeros());
            let fl = c.process_sd_per_sqrt_s;
            cand.cov +=
                Matrix3::from_diagonal(&Vector3::new(fl[0], fl[1], fl[2]).map(|v| v * v)) * dt;
        }
        let Some(f) = s.filter.as_mut() else {
            return Ok(());
        };
        // Process noise, per second: the twist's own covariance over the interval it is a
        // mean of (in the world frame, scaled), the gyro's angle random walk (or the
        // odometry's ω), the floor, and the scale's walk.
        let scale = 1.0 + f.x[3];
        let still = odo.twist == Twist::default();
        let inflate = if odo.slip { c.slip_inflation } else { 1.0 };
        let rate = if still {
            Matrix3::zeros()
        } else {
            odo.cov * (odo.interval_s.clamp(0.0, 1.0) * inflate * scale * scale)
        };
        let (sn, cs) = f.x[2].sin_cos();
        let r = Matrix2::new(cs, -sn, sn, cs);
        let pos = r * rate.fixed_view::<2, 2>(0, 0) * r.transpose();
        let yaw = match imu {
            Some(_) => c.gyro_noise_density.powi(2),
            None => rate[(2, 2)],
        };
        let fl = c.process_sd_per_sqrt_s;
        let walk = if c.scale.estimate {
            c.scale.walk_per_sqrt_s.powi(2)
        } else {
            0.0
        };
        let mut q = Matrix4::zeros();
        q.fixed_view_mut::<2, 2>(0, 0).copy_from(&pos);
        q[(0, 0)] += fl[0] * fl[0];
        q[(1, 1)] += fl[1] * fl[1];
        q[(2, 2)] = yaw + fl[2] * fl[2];
        q[(3, 3)] = walk.max(1e-24);
        let sqrt_q = (q * dt)
            .cholesky()
            .ok_or(FilterError::NotPositiveDefinite("process noise"))?
            .l();
        f.predict::<4, 8, 16>(&sqrt_q, |x, w| {
            let p = propagate(
                &x.fixed_rows::<3>(0).into_owned(),
                &moving(x[3]),
                dt,
                &w.fixed_rows::<3>(0).into_owned(),
            );
            Vector4::new(p[0], p[1], p[2], x[3] + w[3])
        })
    }

    fn apply(&self, s: &mut Snapshot, t_ns: u64, input: &Input) -> Result<(), FilterError> {
        self.predict_to(s, t_ns)?;
        match *input {
            Input::Twist(o) => s.odometry = o,
            Input::YawRate(w) => {
                let tau = self.config.imu_bias_tau_s;
                if tau > 0.0 && s.odometry.twist == Twist::default() {
                    if let Some((t0, _)) = s.imu_rate {
                        let dt =
                            (t_ns.saturating_sub(t0) as f64 * 1e-9).min(self.config.imu_fresh_s);
                        s.imu_bias += (w - s.imu_bias) * (dt / tau).min(1.0);
                    }
                }
                s.imu_rate = Some((t_ns, w));
            }
            Input::SetPose { pose, cov } => {
                let scale = s.filter.map_or(self.initial_scale(), |f| {
                    (f.x[3], f.covariance()[(3, 3)].sqrt())
                });
                let Some(f) = self.start(&pose, &cov, scale) else {
                    s.bad_vision += 1;
                    return Ok(());
                };
                s.filter = Some(f);
                s.candidate = None;
                // Valid (dead reckoning from a known pose), never "tracking" without vision.
                let not_tracking = (self.config.tracking_s * 1e9) as u64 + 1;
                s.last_fix_ns = Some(t_ns.saturating_sub(not_tracking));
            }
            Input::Vision { pose, cov } => {
                let Some(sqrt_r) = cov.cholesky().map(|c| c.l()) else {
                    s.bad_vision += 1;
                    return Ok(());
                };
                if let Some(f) = s.filter.as_mut() {
                    let inn = f.update::<3, 3, 7, 14>(
                        &pose,
                        &[false, false, true],
                        &sqrt_r,
                        self.config.gate_chi2,
                        |x, n| x.fixed_rows::<3>(0) + n,
                    )?;
                    if inn.applied {
                        s.last_fix_ns = Some(t_ns);
                        s.candidate = None;
                        return Ok(());
                    }
                    s.rejected += 1;
                }
                self.consider(s, t_ns, &pose, &cov);
            }
        }
        Ok(())
    }

    /// A frame the filter did not take (none yet, or gated): does it, with the frames
    /// before it, make the case for starting (again) from vision?
    fn consider(&self, s: &mut Snapshot, t_ns: u64, pose: &Vector3<f64>, cov: &Matrix3<f64>) {
        let c = self.config;
        let cand = match s.candidate {
            Some(k) if agree(pose, cov, &k.pose, &k.cov, c.gate_chi2) => Candidate {
                pose: *pose,
                cov: *cov,
                since_ns: k.since_ns,
                frames: k.frames + 1,
            },
            _ => Candidate {
                pose: *pose,
                cov: *cov,
                since_ns: t_ns,
                frames: 1,
            },
        };
        let ready = match s.filter {
            None => cand.frames >= c.init_frames.max(1),
            // Refused, and agreeing with each other, for the whole time.
            Some(_) => {
                let agreeing_for = t_ns.saturating_sub(cand.since_ns) as f64 * 1e-9;
                cand.frames >= c.reinit_frames.max(1) && agreeing_for >= c.reinit_after_s
            }
        };
        if !ready {
            s.candidate = Some(cand);
            return;
        }
        let scale = match s.filter {
            None => self.initial_scale(),
            // The drift that put the filter off may be the scale's: keep its estimate, not
            // its confidence.
            Some(f) => (f.x[3], c.scale.initial_sd),
        };
        if let Some(f) = self.start(pose, cov, scale) {
            if s.filter.is_some() {
                s.reinitialisations += 1;
            }
            s.filter = Some(f);
            s.last_fix_ns = Some(t_ns);
        }
        s.candidate = None;
    }

    /// Takes an input with the time of its event. Late inputs are applied at their own time
    /// and the state re-propagated; the filter's own failures are returned (the estimate is
    /// then left as it was before this input). Returns whether the input was a vision pose
    /// the filter took as a fix at its time (not gated out, not unusable, not a duplicate or
    /// too old; one that started or restarted the filter counts), as of now: a later input
    /// inserted before it may change that.
    pub fn add(&mut self, t_ns: u64, input: Input) -> Result<bool, FilterError> {
        if self.events.iter().any(|(t, i)| *t == t_ns && *i == input) {
            self.stats.duplicates += 1;
            return Ok(false);
        }
        let newest_t = self.events.last().map_or(0, |e| e.0);
        let horizon = newest_t.saturating_sub((self.config.history_s * 1e9) as u64);
        if !self.events.is_empty() && t_ns < horizon.max(self.base.t_ns) {
            self.stats.too_old += 1;
            return Ok(false);
        }
        let at = self.events.partition_point(|(t, _)| *t <= t_ns);
        if at < self.events.len() {
            self.stats.late += 1;
        }
        let saved = (self.events.clone(), self.after.clone(), self.stats);
        self.events.insert(at, (t_ns, input));
        let mut state = if at == 0 {
            self.base
        } else {
            self.after[at - 1]
        };
        self.after.truncate(at);
        let mut fix = false;
        let result = (at..self.events.len()).try_for_each(|j| {
            let (t, inp) = self.events[j];
            // The state before the inserted event, to judge it (not the replayed ones).
            let before = (j == at && matches!(inp, Input::Vision { .. })).then_some(state);
            self.apply(&mut state, t, &inp)?;
            if let Some(before) = before {
                // Taken: not gated out (or gated and then restarting the filter from it), not
                // unusable, and a fix now stamped with its time.
                fix = state.bad_vision == before.bad_vision
                    && state.last_fix_ns == Some(t)
                    && (state.rejected == before.rejected
                        || state.reinitialisations > before.reinitialisations);
            }
            self.after.push(state);
            Ok(())
        });
        if let Err(e) = result {
            (self.events, self.after, self.stats) = saved;
            return Err(e);
        }
        self.stats.events += 1;
        // Forget what is older than the history (the base keeps the state just before).
        let newest_t = self.events.last().map_or(0, |e| e.0);
        let horizon = newest_t.saturating_sub((self.config.history_s * 1e9) as u64);
        let drop = self.events.partition_point(|(t, _)| *t < horizon);
        if drop > 0 {
            self.base = self.after[drop - 1];
            self.events.drain(..drop);
            self.after.drain(..drop);
        }
        Ok(fix)
    }

    /// The filter's motion from `t_from` to `t_to` (world frame: x, y, yaw differences), both
    /// within the history: its state just after the last event at or before the earlier time,
    /// carried by the odometry and IMU events between them alone (a vision fix between them
    /// does not move it). `None` before the filter starts or outside the history.
    pub fn motion(&self, t_from: u64, t_to: u64) -> Option<Vector3<f64>> {
        let (t1, t2) = (t_from.min(t_to), t_from.max(t_to));
        let at = self.events.partition_point(|(t, _)| *t <= t1);
        let mut s = if at == 0 {
            self.base
        } else {
            self.after[at - 1]
        };
        if s.t_ns > t1 {
            return None;
        }
        self.predict_to(&mut s, t1).ok()?;
        let start = s.filter?.x.fixed_rows::<3>(0).into_owned();
        for (t, input) in self.events[at..].iter().take_while(|(t, _)| *t <= t2) {
            if matches!(input, Input::Twist(_) | Input::YawRate(_)) {
                self.apply(&mut s, *t, input).ok()?;
            }
        }
        self.predict_to(&mut s, t2).ok()?;
        let mut d = s.filter?.x.fixed_rows::<3>(0) - start;
        d[2] = wrap(d[2]);
        Some(if t_from <= t_to { d } else { -d })
    }

    /// The estimate at `t_ns` (at or after the newest event), predicted with the twist in use.
    pub fn estimate(&self, t_ns: u64) -> Result<Estimate, FilterError> {
        let mut s = *self.newest();
        self.predict_to(&mut s, t_ns)?;
        let (pose, cov, scale) = match &s.filter {
            Some(f) => {
                let p = f.covariance();
                (
                    f.x.fixed_rows::<3>(0).into_owned(),
                    p.fixed_view::<3, 3>(0, 0).into_owned(),
                    (f.x[3], p[(3, 3)].sqrt()),
                )
            }
            None => (
                Vector3::zeros(),
                Matrix3::identity() * f64::INFINITY,
                self.initial_scale(),
            ),
        };
        let age = match s.filter {
            Some(_) => s.last_fix_ns.map(|f| t_ns.saturating_sub(f)),
            None => None,
        };
        let position_sd = (cov[(0, 0)] + cov[(1, 1)]).sqrt();
        let validity = match age {
            None => Validity::Initialising,
            Some(a) if a as f64 * 1e-9 > self.config.lost_after_s => Validity::Lost,
            _ if position_sd.is_nan() || position_sd > self.config.lost_position_sd_m => {
                Validity::Lost
            }
            Some(a) if a as f64 * 1e-9 <= self.config.tracking_s => Validity::Tracking,
            Some(_) => Validity::DeadReckoning,
        };
        Ok(Estimate {
            t_ns,
            pose,
            cov,
            twist: s.odometry.twist,
            validity,
            age_of_last_fix_ns: age,
            imu_bias_radps: s.imu_bias,
            odometry_scale: scale,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sr_cdkf::wrap;

    #[test]
    fn a_set_pose_starts_the_filter_there_as_dead_reckoning() {
        let mut e = Estimator::new(cfg());
        let pose = Vector3::new(12.0, -3.0, 0.7);
        let cov = Matrix3::from_diagonal(&Vector3::new(1e-4, 1e-4, 1e-6));
        e.add(1_000 * MS, Input::Twist(Odometry::exact(Twist::default())))
            .unwrap();
        assert_eq!(
            e.estimate(1_000 * MS).unwrap().validity,
            Validity::Initialising
        );
        e.add(1_100 * MS, Input::SetPose { pose, cov }).unwrap();
        let est = e.estimate(1_200 * MS).unwrap();
        assert_eq!(est.validity, Validity::DeadReckoning);
        assert!(
            (est.pose - pose).norm() < 1e-9,
            "standing still, it stays there"
        );
        assert!((est.cov[(0, 0)] - 1e-4).abs() < 1e-5);
        // A bad covariance is refused, not a NaN state.
        let mut e2 = Estimator::new(cfg());
        e2.add(
            1_000 * MS,
            Input::SetPose {
                pose,
                cov: Matrix3::zeros() - Matrix3::identity(),
            },
        )
        .unwrap();
        assert_eq!(
            e2.estimate(1_000 * MS).unwrap().validity,
            Validity::Initialising
        );
    }

    const MS: u64 = 1_000_000;

    /// The defaults, starting from the first frame (these tests are about other things).
    fn cfg() -> EstimatorConfig {
        EstimatorConfig {
            init_frames: 1,
            ..EstimatorConfig::default()
        }
    }

    fn twist() -> Twist {
        Twist {
            vx_mps: 0.5,
            vy_mps: 0.1,
            omega_radps: 0.1,
        }
    }

    /// The true pose at t (seconds) of an AGV starting at (10, 5, 0.3) with constant twist.
    fn truth(t_s: f64) -> Vector3<f64> {
        let mut p = Vector3::new(10.0, 5.0, 0.3);
        let steps = (t_s / 0.001).round() as usize;
        for _ in 0..steps {
            p = propagate(&p, &twist(), 0.001, &Vector3::zeros());
        }
        p
    }

    fn vision(t_s: f64, offset: f64) -> Input {
        Input::Vision {
            pose: truth(t_s) + Vector3::new(offset, -offset, 0.0),
            cov: Matrix3::from_diagonal(&Vector3::new(4e-6, 4e-6, 1e-6)),
        }
    }

    /// Events of 4 s: odometry at 10 Hz, vision at 5 Hz exposed at t but arriving 0.2 s
    /// later, with a ±2 mm alternating error. Returns (arrival time, event time, input).
    fn session() -> Vec<(u64, u64, Input)> {
        let mut ev = Vec::new();
        for k in 0..40u64 {
            ev.push((
                k * 100 * MS,
                k * 100 * MS,
                Input::Twist(Odometry::exact(twist())),
            ));
        }
        for k in 0..20u64 {
            let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
            ev.push((
                k * 200 * MS + 200 * MS,
                k * 200 * MS,
                vision(k as f64 * 0.2, 0.002 * sign),
            ));
        }
        ev.sort_by_key(|e| e.0);
        ev
    }

    /// The motion between two moments is the odometry's between them, both ways round, and a
    /// vision fix between them (which moves the estimate) does not move it.
    #[test]
    fn the_motion_between_two_moments_is_the_odometrys_alone() {
        let mut e = Estimator::new(cfg());
        assert!(e.motion(0, MS).is_none(), "no filter yet");
        for (t, input) in session().into_iter().map(|(_, t, i)| (t, i)) {
            e.add(t, input).unwrap();
        }
        let (a, b) = (2_010 * MS, 2_230 * MS);
        let m = e.motion(a, b).unwrap();
        // The truth's own motion over 0.22 s at 0.5 m/s (the twist is exact here), to what the
        // filter's yaw and scale leave: micrometres of 0.11 m.
        let want = truth(2.23) - truth(2.01);
        assert!((m - want).norm() < 3e-5, "{} off {want}", m - want);
        let back = e.motion(b, a).unwrap();
        assert!((back + m).norm() < 1e-15, "{back} against {m}");
        // A fix at 2.2 s lies between them; the motion is the same without it.
        let mut without = Estimator::new(cfg());
        for (t, input) in session().into_iter().map(|(_, t, i)| (t, i)) {
            if t != 2_200 * MS || matches!(input, Input::Twist(_)) {
                without.add(t, input).unwrap();
            }
        }
        let m2 = without.motion(a, b).unwrap();
        assert!((m2 - m).norm() < 1e-4, "{m2} against {m}");
        // Older than the history: none.
        assert!(e.motion(0, MS).is_none());
    }

    #[test]
    fn late_vision_applied_at_its_exposure_beats_applying_it_on_arrival() {
        let mut compensated = Estimator::new(cfg());
        let mut naive = Estimator::new(cfg());
        let (mut e_comp, mut e_naive) = (0.0f64, 0.0f64);
        for (arrive, event, input) in session() {
            compensated.add(event, input).unwrap();
            naive.add(arrive, input).unwrap();
            if arrive > 1_000 * MS && matches!(input, Input::Vision { .. }) {
                let t = arrive as f64 * 1e-9;
                let c = compensated.estimate(arrive).unwrap();
                let n = naive.estimate(arrive).unwrap();
                e_comp = e_comp.max((c.pose - truth(t)).fixed_rows::<2>(0).norm());
                e_naive = e_naive.max((n.pose - truth(t)).fixed_rows::<2>(0).norm());
            }
        }
        eprintln!("largest error: compensated {e_comp:.6} m, applied on arrival {e_naive:.6} m");
        // Applied on arrival, a fix describes where the AGV was 0.2 s ago: ~0.1 m behind.
        assert!(e_naive > 0.05, "naive {e_naive}");
        assert!(e_comp < 0.005, "compensated {e_comp}");
        assert!(compensated.stats().late >= 19);
    }

    #[test]
    fn the_order_of_arrival_does_not_change_the_estimate() {
        let mut a = Estimator::new(cfg());
        let mut b = Estimator::new(cfg());
        let ev = session();
        for (_, t, i) in &ev {
            a.add(*t, *i).unwrap();
        }
        // The same events, in a scrambled order within the history, and some twice.
        let mut scrambled: Vec<_> = ev.iter().map(|(_, t, i)| (*t, *i)).collect();
        for chunk in scrambled.chunks_mut(7) {
            chunk.reverse();
        }
        for (t, i) in &scrambled {
            b.add(*t, *i).unwrap();
        }
        // Repeats: the newest five again (duplicates), and the first one (too old by now).
        let mut newest: Vec<_> = ev.iter().map(|(_, t, i)| (*t, *i)).collect();
        newest.sort_by_key(|e| e.0);
        for (t, i) in newest.iter().rev().take(5).chain(newest.first()) {
            b.add(*t, *i).unwrap();
        }
        let t_end = 4_000 * MS;
        assert_eq!(a.estimate(t_end).unwrap(), b.estimate(t_end).unwrap());
        assert_eq!(b.stats().duplicates, 5);
        assert!(b.stats().too_old >= 1);
    }

    #[test]
    fn validity_goes_from_initialising_to_tracking_to_dead_reckoning_to_lost() {
        let mut e = Estimator::new(cfg());
        e.add(0, Input::Twist(Odometry::exact(twist()))).unwrap();
        assert_eq!(e.estimate(0).unwrap().validity, Validity::Initialising);
        e.add(100 * MS, vision(0.1, 0.0)).unwrap();
        assert_eq!(e.estimate(150 * MS).unwrap().validity, Validity::Tracking);
        // The target is lost: odometry goes on for 7 s.
        for k in 2..=20u64 {
            e.add(k * 100 * MS, Input::Twist(Odometry::exact(twist())))
                .unwrap();
        }
        assert_eq!(
            e.estimate(2_000 * MS).unwrap().validity,
            Validity::DeadReckoning
        );
        for k in 21..72u64 {
            e.add(k * 100 * MS, Input::Twist(Odometry::exact(twist())))
                .unwrap();
        }
        let late = e.estimate(7_100 * MS).unwrap();
        assert_eq!(late.validity, Validity::Lost);
        assert!(!late.validity.is_valid());
        assert_eq!(late.age_of_last_fix_ns, Some(7_000 * MS));
    }

    #[test]
    fn outliers_are_gated_and_counted_and_old_events_refused() {
        let mut e = Estimator::new(cfg());
        assert!(!e.add(0, Input::Twist(Odometry::exact(twist()))).unwrap());
        // (`cfg` starts the filter from one frame: the first is taken.)
        assert!(e.add(100 * MS, vision(0.1, 0.0)).unwrap());
        assert!(
            !e.add(100 * MS, vision(0.1, 0.0)).unwrap(),
            "a duplicate is no fix"
        );
        // Half a metre off: a reflection, gated out, no fix.
        assert!(!e.add(200 * MS, vision(0.2, 0.5)).unwrap());
        assert_eq!(e.stats().rejected, 1);
        assert!(
            e.add(150 * MS, vision(0.15, 0.0)).unwrap(),
            "a late frame is a fix"
        );
        // Another camera's frame at the same time, half a metre off: gated, no fix (though the
        // state already holds a fix of that time).
        assert!(!e.add(150 * MS, vision(0.15, 0.5)).unwrap());
        let est = e.estimate(200 * MS).unwrap();
        assert!((est.pose - truth(0.2)).fixed_rows::<2>(0).norm() < 0.01);
        for k in 3..40u64 {
            e.add(k * 100 * MS, Input::Twist(Odometry::exact(twist())))
                .unwrap();
        }
        // 3.8 s late: beyond the history, no fix.
        assert!(!e.add(100 * MS, vision(0.1, 0.0)).unwrap());
        assert_eq!(e.stats().too_old, 1);
        assert!(wrap(est.pose[2] - truth(0.2)[2]).abs() < 0.01);
    }

    #[test]
    fn the_imu_bias_is_learnt_at_standstill_and_taken_off_the_rate() {
        let bias = 0.02f64.to_radians();
        let mut e = Estimator::new(cfg());
        let cov = Matrix3::identity() * 1e-6;
        e.add(
            0,
            Input::Vision {
                pose: Vector3::zeros(),
                cov,
            },
        )
        .unwrap();
        e.add(0, Input::Twist(Odometry::exact(Twist::default())))
            .unwrap();
        // 10 s still: the IMU reads only its bias.
        for k in 1..600u64 {
            e.add(k * 1_000_000_000 / 60, Input::YawRate(bias)).unwrap();
        }
        let est = e.estimate(9_990 * MS).unwrap();
        // (While it is learnt, the yaw drifts by ∫ bias·e^(−t/τ) dt = bias·τ.)
        let yaw0 = est.pose[2];
        // Five time constants: within e⁻⁵ = 0.7 %.
        assert!(
            (est.imu_bias_radps - bias).abs() < 0.01 * bias,
            "{}",
            est.imu_bias_radps
        );
        // The rate is then taken off: 5 s of turning at 0.1 rad/s measured with the bias.
        let turn = Twist {
            omega_radps: 0.1,
            ..Twist::default()
        };
        e.add(10_000 * MS, Input::Twist(Odometry::exact(turn)))
            .unwrap();
        for k in 600..=900u64 {
            e.add(k * 1_000_000_000 / 60, Input::YawRate(0.1 + bias))
                .unwrap();
        }
        let est = e.estimate(15_000 * MS).unwrap();
        // (The uncorrected bias would be 1.7e-3 rad off by now.)
        assert!(
            (est.pose[2] - yaw0 - 0.5).abs() < 1e-4,
            "{}",
            est.pose[2] - yaw0
        );
        // Moving, the bias estimate is left alone.
        assert!((est.imu_bias_radps - bias).abs() < 0.01 * bias);
    }

    fn odometry(twist: Twist) -> Input {
        Input::Twist(Odometry {
            twist,
            cov: Matrix3::from_diagonal(&Vector3::new(2.5e-5, 2.5e-5, 1e-6)),
            interval_s: 0.1,
            slip: false,
        })
    }

    #[test]
    fn a_wrong_first_frame_does_not_start_the_filter() {
        // With the defaults, three frames that agree start it; a wild first one does not.
        let mut e = Estimator::new(EstimatorConfig::default());
        e.add(0, odometry(twist())).unwrap();
        e.add(40 * MS, vision(0.04, 0.05)).unwrap(); // 5 cm off: a reflection
        for k in 2..=4u64 {
            e.add(k * 40 * MS, vision(k as f64 * 0.04, 0.0)).unwrap();
            let est = e.estimate(k * 40 * MS).unwrap();
            if k < 4 {
                assert_eq!(est.validity, Validity::Initialising, "frame {k}");
            } else {
                assert_eq!(est.validity, Validity::Tracking);
                let err = (est.pose - truth(0.16)).fixed_rows::<2>(0).norm();
                assert!(err < 0.005, "{err}");
            }
        }
    }

    #[test]
    fn a_filter_that_is_wrong_starts_again_from_vision_that_agrees_with_itself() {
        // The filter believes it is 10 cm from where vision (right) keeps seeing it, and is
        // confident: every frame is gated. After 1 s of frames that agree with each other,
        // vision wins, counted; outliers alone never do that.
        // (The pose is set 2 s in, long after any fix: the frames after it must still agree
        // for a whole second before they override it.)
        let mut e = Estimator::new(cfg());
        e.add(0, odometry(twist())).unwrap();
        e.add(
            2_000 * MS,
            Input::SetPose {
                pose: truth(2.0) + Vector3::new(0.1, 0.0, 0.0),
                cov: Matrix3::from_diagonal(&Vector3::new(1e-6, 1e-6, 1e-8)),
            },
        )
        .unwrap();
        let mut back_at = None;
        for k in 51..=125u64 {
            let t = k * 40 * MS;
            if k % 5 == 0 {
                e.add(t, odometry(twist())).unwrap();
            }
            e.add(t, vision(k as f64 * 0.04, 0.0)).unwrap();
            let est = e.estimate(t).unwrap();
            let err = (est.pose - truth(k as f64 * 0.04))
                .fixed_rows::<2>(0)
                .norm();
            if back_at.is_none() && err < 0.005 {
                back_at = Some(k as f64 * 0.04 - 2.0);
                assert_eq!(est.validity, Validity::Tracking);
            }
        }
        let back = back_at.expect("never back to vision");
        assert!((1.0..=1.5).contains(&back), "back after {back} s");
        assert_eq!(e.stats().reinitialisations, 1);
        assert!(e.stats().rejected >= 25);

        // Outliers that disagree with each other keep being refused.
        let mut o = Estimator::new(cfg());
        o.add(0, odometry(twist())).unwrap();
        o.add(0, vision(0.0, 0.0)).unwrap();
        for k in 1..=75u64 {
            let t = k * 40 * MS;
            if k % 5 == 0 {
                o.add(t, odometry(twist())).unwrap();
            }
            let wild = if k % 2 == 0 { 0.2 } else { -0.2 };
            o.add(t, vision(k as f64 * 0.04, wild)).unwrap();
        }
        assert_eq!(o.stats().reinitialisations, 0);
        let est = o.estimate(3_000 * MS).unwrap();
        assert!((est.pose - truth(3.0)).fixed_rows::<2>(0).norm() < 0.01);
    }

    #[test]
    fn the_odometrys_scale_is_learnt_and_dead_reckoning_gains_from_it() {
        // The wheels report 3 % too little; vision at 25 Hz for 20 s, then 5 s without.
        let reported = Twist {
            vx_mps: twist().vx_mps / 1.03,
            vy_mps: twist().vy_mps / 1.03,
            omega_radps: twist().omega_radps / 1.03,
        };
        let run = |scale: ScaleModel| {
            let mut e = Estimator::new(EstimatorConfig { scale, ..cfg() });
            for k in 0..=625u64 {
                let t = k * 40 * MS;
                if k % 5 == 0 {
                    e.add(t, odometry(reported)).unwrap();
                }
                if k <= 500 {
                    let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
                    e.add(t, vision(k as f64 * 0.04, 0.002 * sign)).unwrap();
                }
            }
            let est = e.estimate(25_000 * MS).unwrap();
            (est, (est.pose - truth(25.0)).fixed_rows::<2>(0).norm())
        };
        let (learnt, err_learnt) = run(ScaleModel::default());
        let (_, err_fixed) = run(ScaleModel {
            estimate: false,
            ..ScaleModel::default()
        });
        assert!(
            (learnt.odometry_scale.0 - 0.03).abs() < 0.002,
            "{:?}",
            learnt.odometry_scale
        );
        // 5 s at 0.51 m/s with 3 % too little: 77 mm short without the scale.
        assert!(err_fixed > 0.05, "{err_fixed}");
        assert!(err_learnt < 0.01, "{err_learnt}");
        assert_eq!(learnt.validity, Validity::DeadReckoning);
    }
}
