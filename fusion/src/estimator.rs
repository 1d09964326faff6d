//! The estimator around the SR-CDKF (SPEC §3.11–3.12): odometry and IMU drive the prediction,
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
use crate::sr_cdkf::{FilterError, SrCdkf};
use nalgebra::{Matrix3, Vector3};

/// Settings of the estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimatorConfig {
    /// Process noise: standard deviation per √second of x, y (m) and yaw (rad). The default
    /// comes from the sensors' error budget: a four-wheel-steering twist from four wheels at
    /// 3 mm/s + 0.5 % speed noise per 0.1 s telegram is good to about 2.3 mm/s, 0.7 mm per √s,
    /// rounded up to 1 mm/√s for what is not modelled; the IMU's 0.038 °/s per 60 Hz sample is
    /// 0.09 mrad/√s, rounded up to 0.2 mrad/√s. (The paper's R_w of 2 mm / 2 mm / 0.002 rad per
    /// 0.1 s step would be 6.3 mm and 6.3 mrad per √s.)
    pub process_sd_per_sqrt_s: [f64; 3],
    /// How long events are kept for late measurements, seconds (≥ the largest vision lag).
    pub history_s: f64,
    /// Squared Mahalanobis distance beyond which a vision pose is rejected (χ², 3 dof:
    /// 16.27 = 99.9 %).
    pub gate_chi2: f64,
    /// A vision fix younger than this keeps the state `tracking`, seconds.
    pub tracking_s: f64,
    /// Without a vision fix for longer, the state is `lost`, seconds (SPEC: 5 s).
    pub lost_after_s: f64,
    /// A position standard deviation above this makes the state `lost`, m.
    pub lost_position_sd_m: f64,
    /// The IMU's yaw rate replaces the odometry's if it is younger than this, seconds.
    pub imu_fresh_s: f64,
    /// Time constant of the IMU bias estimate, seconds (0: no bias estimate). While the
    /// odometry reports standstill (all wheels exactly still), the IMU's yaw rate is its bias;
    /// the estimate follows it with this time constant and is subtracted from every rate.
    pub imu_bias_tau_s: f64,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        Self {
            process_sd_per_sqrt_s: [0.001, 0.001, 0.0002],
            history_s: 2.0,
            gate_chi2: 16.27,
            tracking_s: 1.0,
            lost_after_s: 5.0,
            lost_position_sd_m: 0.05,
            imu_fresh_s: 0.1,
            imu_bias_tau_s: 2.0,
        }
    }
}

/// Validity of the output (SPEC §3.12).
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

/// An input of the estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Input {
    /// The body twist from four-wheel-steering odometry.
    Twist(Twist),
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
    /// The body twist in use.
    pub twist: Twist,
    /// Validity.
    pub validity: Validity,
    /// Age of the last vision fix used, ns (`None`: none yet).
    pub age_of_last_fix_ns: Option<u64>,
    /// The IMU yaw-rate bias estimate, rad/s.
    pub imu_bias_radps: f64,
}

#[derive(Debug, Clone, Copy)]
struct Snapshot {
    filter: Option<SrCdkf<3>>,
    t_ns: u64,
    twist: Twist,
    imu_rate: Option<(u64, f64)>,
    imu_bias: f64,
    last_fix_ns: Option<u64>,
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
                twist: Twist::default(),
                imu_rate: None,
                imu_bias: 0.0,
                last_fix_ns: None,
            },
            stats: EstimatorStats::default(),
        }
    }

    /// The counters.
    pub fn stats(&self) -> EstimatorStats {
        self.stats
    }

    fn newest(&self) -> &Snapshot {
        self.after.last().unwrap_or(&self.base)
    }

    fn predict_to(&self, s: &mut Snapshot, t_ns: u64) -> Result<(), FilterError> {
        let dt = t_ns.saturating_sub(s.t_ns) as f64 * 1e-9;
        s.t_ns = s.t_ns.max(t_ns);
        let Some(f) = s.filter.as_mut() else {
            return Ok(());
        };
        if dt <= 0.0 {
            return Ok(());
        }
        let mut twist = s.twist;
        if let Some((t_imu, w)) = s.imu_rate {
            if (t_ns.saturating_sub(t_imu) as f64) * 1e-9 <= self.config.imu_fresh_s {
                twist.omega_radps = w - s.imu_bias;
            }
        }
        let sd = self.config.process_sd_per_sqrt_s.map(|v| v * dt.sqrt());
        let sqrt_q = Matrix3::from_diagonal(&Vector3::new(sd[0], sd[1], sd[2]));
        f.predict::<3, 6, 12>(&sqrt_q, |x, w| propagate(x, &twist, dt, w))
    }

    fn apply(&mut self, s: &mut Snapshot, t_ns: u64, input: &Input) -> Result<(), FilterError> {
        self.predict_to(s, t_ns)?;
        match *input {
            Input::Twist(t) => s.twist = t,
            Input::YawRate(w) => {
                let tau = self.config.imu_bias_tau_s;
                if tau > 0.0 && s.twist == Twist::default() {
                    if let Some((t0, _)) = s.imu_rate {
                        let dt =
                            (t_ns.saturating_sub(t0) as f64 * 1e-9).min(self.config.imu_fresh_s);
                        s.imu_bias += (w - s.imu_bias) * (dt / tau).min(1.0);
                    }
                }
                s.imu_rate = Some((t_ns, w));
            }
            Input::SetPose { pose, cov } => {
                let Some(sqrt_p) = cov.cholesky().map(|c| c.l()) else {
                    self.stats.bad_vision += 1;
                    return Ok(());
                };
                s.filter = Some(SrCdkf::new(pose, sqrt_p, [false, false, true]));
                // Valid (dead reckoning from a known pose), never "tracking" without vision.
                let not_tracking = (self.config.tracking_s * 1e9) as u64 + 1;
                s.last_fix_ns = Some(t_ns.saturating_sub(not_tracking));
            }
            Input::Vision { pose, cov } => {
                let Some(sqrt_r) = cov.cholesky().map(|c| c.l()) else {
                    self.stats.bad_vision += 1;
                    return Ok(());
                };
                match s.filter.as_mut() {
                    None => {
                        s.filter = Some(SrCdkf::new(pose, sqrt_r, [false, false, true]));
                        s.last_fix_ns = Some(t_ns);
                    }
                    Some(f) => {
                        let inn = f.update::<3, 3, 6, 12>(
                            &pose,
                            &[false, false, true],
                            &sqrt_r,
                            self.config.gate_chi2,
                            |x, n| x + n,
                        )?;
                        if inn.applied {
                            s.last_fix_ns = Some(t_ns);
                        } else {
                            self.stats.rejected += 1;
                        }
                    }
                }
            }
        }
        Ok(())
    }

    /// Takes an input with the time of its event. Late inputs are applied at their own time
    /// and the state re-propagated; the filter's own failures are returned (the estimate is
    /// then left as it was before this input).
    pub fn add(&mut self, t_ns: u64, input: Input) -> Result<(), FilterError> {
        if self.events.iter().any(|(t, i)| *t == t_ns && *i == input) {
            self.stats.duplicates += 1;
            return Ok(());
        }
        let newest_t = self.events.last().map_or(0, |e| e.0);
        let horizon = newest_t.saturating_sub((self.config.history_s * 1e9) as u64);
        if !self.events.is_empty() && t_ns < horizon.max(self.base.t_ns) {
            self.stats.too_old += 1;
            return Ok(());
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
        let result = (at..self.events.len()).try_for_each(|j| {
            let (t, inp) = self.events[j];
            self.apply(&mut state, t, &inp)?;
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
        Ok(())
    }

    /// The estimate at `t_ns` (at or after the newest event), predicted with the twist in use.
    pub fn estimate(&self, t_ns: u64) -> Result<Estimate, FilterError> {
        let mut s = *self.newest();
        self.predict_to(&mut s, t_ns)?;
        let age = s.last_fix_ns.map(|f| t_ns.saturating_sub(f));
        let (pose, cov) = match &s.filter {
            Some(f) => (f.x, f.covariance()),
            None => (Vector3::zeros(), Matrix3::identity() * f64::INFINITY),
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
            twist: s.twist,
            validity,
            age_of_last_fix_ns: age,
            imu_bias_radps: s.imu_bias,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sr_cdkf::wrap;

    #[test]
    fn a_set_pose_starts_the_filter_there_as_dead_reckoning() {
        let mut e = Estimator::new(EstimatorConfig::default());
        let pose = Vector3::new(12.0, -3.0, 0.7);
        let cov = Matrix3::from_diagonal(&Vector3::new(1e-4, 1e-4, 1e-6));
        e.add(1_000 * MS, Input::Twist(Twist::default())).unwrap();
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
        let mut e2 = Estimator::new(EstimatorConfig::default());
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
            ev.push((k * 100 * MS, k * 100 * MS, Input::Twist(twist())));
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

    #[test]
    fn late_vision_applied_at_its_exposure_beats_applying_it_on_arrival() {
        let mut compensated = Estimator::new(EstimatorConfig::default());
        let mut naive = Estimator::new(EstimatorConfig::default());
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
        let mut a = Estimator::new(EstimatorConfig::default());
        let mut b = Estimator::new(EstimatorConfig::default());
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
        let mut e = Estimator::new(EstimatorConfig::default());
        e.add(0, Input::Twist(twist())).unwrap();
        assert_eq!(e.estimate(0).unwrap().validity, Validity::Initialising);
        e.add(100 * MS, vision(0.1, 0.0)).unwrap();
        assert_eq!(e.estimate(150 * MS).unwrap().validity, Validity::Tracking);
        // The target is lost: odometry goes on for 7 s.
        for k in 2..72u64 {
            e.add(k * 100 * MS, Input::Twist(twist())).unwrap();
        }
        assert_eq!(
            e.estimate(2_000 * MS).unwrap().validity,
            Validity::DeadReckoning
        );
        let late = e.estimate(7_100 * MS).unwrap();
        assert_eq!(late.validity, Validity::Lost);
        assert!(!late.validity.is_valid());
        assert_eq!(late.age_of_last_fix_ns, Some(7_000 * MS));
    }

    #[test]
    fn outliers_are_gated_and_counted_and_old_events_refused() {
        let mut e = Estimator::new(EstimatorConfig::default());
        e.add(0, Input::Twist(twist())).unwrap();
        e.add(100 * MS, vision(0.1, 0.0)).unwrap();
        e.add(200 * MS, vision(0.2, 0.5)).unwrap(); // half a metre off: a reflection
        assert_eq!(e.stats().rejected, 1);
        let est = e.estimate(200 * MS).unwrap();
        assert!((est.pose - truth(0.2)).fixed_rows::<2>(0).norm() < 0.01);
        for k in 3..40u64 {
            e.add(k * 100 * MS, Input::Twist(twist())).unwrap();
        }
        e.add(100 * MS, vision(0.1, 0.0)).unwrap(); // 3.8 s late: beyond the history
        assert_eq!(e.stats().too_old, 1);
        assert!(wrap(est.pose[2] - truth(0.2)[2]).abs() < 0.01);
    }

    #[test]
    fn the_imu_bias_is_learnt_at_standstill_and_taken_off_the_rate() {
        let bias = 0.02f64.to_radians();
        let mut e = Estimator::new(EstimatorConfig::default());
        let cov = Matrix3::identity() * 1e-6;
        e.add(
            0,
            Input::Vision {
                pose: Vector3::zeros(),
                cov,
            },
        )
        .unwrap();
        e.add(0, Input::Twist(Twist::default())).unwrap();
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
        e.add(10_000 * MS, Input::Twist(turn)).unwrap();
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
}
