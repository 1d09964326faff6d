//! The fusion node's logic, without the bus: messages in (odometry twists, IMU yaw rates,
//! vision poses of the rotation centre), poses of the control centre out at a fixed rate of
//! message time. The bus node and the simulator both run this, so that the same messages
//! always give the same poses.
//!
//! Timing rules:
//! - A PLC telegram's speeds are the wheels' mean over the interval since the previous telegram
//!   (encoder counts per interval): its twist is applied from the previous telegram's time.
//! - Vision is applied at its exposure time, however late it arrives (the estimator's history).
//! - The output clock is the newest odometry or IMU time: an output is due each time it
//!   crosses the next multiple of the output period.

use crate::estimator::{Estimate, Estimator, EstimatorConfig, Input, Odometry};
use crate::kinematics::Twist;
use crate::mounting::Mounting;
use crate::relation::{ChainRelation, Frame, RelationEstimate, RelationModel};
use crate::sr_cdkf::FilterError;
use nalgebra::{Matrix3, Vector3};

/// A message for the node.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Message {
    /// A body twist from a PLC telegram sampled at `t_ns`.
    Twist {
        /// The telegram's time, ns.
        t_ns: u64,
        /// The twist.
        twist: Twist,
        /// Its covariance as the odometry reports it (vx, vy, ω; SI units squared; zero:
        /// taken as exact).
        cov: Matrix3<f64>,
        /// The odometry flags slip or a bad wheel.
        slip: bool,
    },
    /// An IMU yaw rate sampled at `t_ns`.
    YawRate {
        /// Sample time, ns.
        t_ns: u64,
        /// Rate, rad/s.
        omega_radps: f64,
    },
    /// A vision pose of a camera's rotation centre exposed at `t_ns`.
    Vision {
        /// Exposure time, ns.
        t_ns: u64,
        /// Which camera: 0 the front (or only) one, 1 the back one ([`NodeConfig::back`]).
        camera: u8,
        /// `[x, y, θ]` of the rotation centre.
        pose: Vector3<f64>,
        /// Its covariance.
        cov: Matrix3<f64>,
        /// Where the camera saw its target from, if the sender knows the target's placement:
        /// the chain's vibration is then grown to that distance and view angle
        /// ([`NodeConfig::vision_vibration_at_m`]).
        sight: Option<Sight>,
    },
    /// The control centre is at `pose` at `t_ns` (the PLC's "set pose" command).
    SetPose {
        /// When, ns.
        t_ns: u64,
        /// `[x, y, θ]` of the control centre.
        pose: Vector3<f64>,
        /// Its covariance.
        cov: Matrix3<f64>,
    },
}

impl Message {
    /// The time it describes, ns.
    pub fn t_ns(&self) -> u64 {
        match *self {
            Message::Twist { t_ns, .. }
            | Message::YawRate { t_ns, .. }
            | Message::Vision { t_ns, .. }
            | Message::SetPose { t_ns, .. } => t_ns,
        }
    }
}

/// How a camera saw the target of a frame: from how far and how far off its normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sight {
    /// Rotation centre to the target's centre, m.
    pub distance_m: f64,
    /// The line of sight's angle off the target's normal, rad.
    pub view_rad: f64,
    /// The line of sight's direction in the world, from the target to the rotation centre,
    /// rad.
    pub bearing_rad: f64,
}

impl Sight {
    /// The sight of a rotation centre at `centre_m` (world) on the target placed at `p`.
    pub fn of(p: &crate::handover::Placement, centre_m: &nalgebra::Vector2<f64>) -> Self {
        let (distance_m, view_rad) = p.view(centre_m);
        let los = centre_m - p.centre_m;
        Self {
            distance_m,
            view_rad,
            bearing_rad: los[1].atan2(los[0]),
        }
    }
}

/// The mount's vibration a frame seen from `sight` carries, from the `extra` covariance
/// measured at a standstill `at_m` from a target, head-on (`calibrate vibration`). The paper
/// measured vision's error as an ellipse along the line of sight that grows with distance
/// and view angle (Eq. 11, [`crate::vision::eq11_growth`]) and traces it to the vibration; so
/// the measured position variance (its mean over x and y) is taken as that ellipse's at the
/// standstill, and a frame seen from further away gets the ellipse at its own sight, turned
/// along its line of sight. Nearer than the standstill it keeps the standstill's size (turned
/// and shaped for its view angle): a real mount's vibration need not shrink as Eq. 11's error
/// does, and a fusion that believed it would be over-confident there. Yaw's σ grows ∝
/// distance, and likewise never below the measured one. Unchanged without a sight, with
/// `at_m` 0, or where the growth is not a finite number.
pub fn vibration_at(extra: &Matrix3<f64>, at_m: f64, sight: Option<Sight>) -> Matrix3<f64> {
    let Some(s) = sight.filter(|s| {
        at_m > 0.0
            && at_m.is_finite()
            && s.distance_m.is_finite()
            && s.view_rad.is_finite()
            && s.bearing_rad.is_finite()
    }) else {
        return *extra;
    };
    // The ellipse's semi-axes in units of its major one at 6 m head-on.
    let (qx6, qy6) = crate::vision::eq11(6.0, 0.0);
    let minor_6m = (qy6 / qx6).sqrt();
    let axes = |d: f64, a: f64| {
        let (major, minor, yaw) = crate::vision::eq11_growth(d, a);
        (major * major, (minor * minor_6m).powi(2), yaw)
    };
    let (major2, minor2, yaw) = axes(s.distance_m.max(at_m), s.view_rad);
    let (major2_at, minor2_at, yaw_at) = axes(at_m, 0.0);
    let per = (extra[(0, 0)] + extra[(1, 1)]) / (major2_at + minor2_at);
    let r = nalgebra::Rotation2::new(s.bearing_rad).into_inner();
    let pos = r * nalgebra::Matrix2::new(per * major2, 0.0, 0.0, per * minor2) * r.transpose();
    let mut out = Matrix3::zeros();
    out.fixed_view_mut::<2, 2>(0, 0).copy_from(&pos);
    out[(2, 2)] = extra[(2, 2)] * (yaw / yaw_at).powi(2);
    if out.iter().all(|v| v.is_finite()) {
        out
    } else {
        *extra
    }
}

/// Settings of the node.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NodeConfig {
    /// The estimator's settings.
    pub estimator: EstimatorConfig,
    /// Where the rotation centre sits on the AGV.
    pub mounting: Mounting,
    /// Output period, ns (0: an output for every odometry or IMU message).
    pub output_period_ns: u64,
    /// Added to every vision covariance (rotation-centre x, y, yaw; SI): the mount's vibration,
    /// which a frame's own covariance cannot see (it moves all LEDs together). Measure it with
    /// the AGV standing, as the spread of `vision/pose` beyond what its covariance says.
    pub vision_extra_cov: Matrix3<f64>,
    /// The distance from the target `vision_extra_cov` was measured at, m (the standstill of
    /// `calibrate vibration`): a frame whose message says where it was seen from gets the
    /// vibration grown to that sight ([`vibration_at`]). 0: the same at every distance.
    pub vision_vibration_at_m: f64,
    /// How vision's errors are correlated from frame to frame.
    pub vision_correlation: VisionCorrelation,
    /// The second (back) camera's chain, if the AGV has one: its own rotation centre, mount
    /// vibration and correlation (camera 1 on `vision/pose`).
    pub back: Option<ChainConfig>,
}

/// What the node knows of one camera chain: where its rotation centre sits and how its mount
/// vibrates beyond what a frame's covariance says.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChainConfig {
    /// Where the rotation centre sits on the AGV.
    pub mounting: Mounting,
    /// Added to every vision covariance of this camera (see [`NodeConfig::vision_extra_cov`]).
    pub vision_extra_cov: Matrix3<f64>,
    /// Where that was measured, m (see [`NodeConfig::vision_vibration_at_m`]).
    pub vision_vibration_at_m: f64,
    /// How this camera's errors are correlated from frame to frame.
    pub vision_correlation: VisionCorrelation,
    /// The back chain's: how its relation to the front chain is estimated online
    /// ([`crate::relation`]). Unused for the front chain.
    pub relation: RelationModel,
}

/// Cameras a node takes vision from: front (0) and back (1).
pub const MAX_CAMERAS: usize = 2;

/// The fusion node's settings as an integrator writes them (`agvloc fusion`'s flags): the
/// rotation centre in mm, the mount's vibration σ in mm and degrees, vision's correlation, the
/// output rate. [`NodeSettings::config`] turns them into a [`NodeConfig`] by one rule, so that
/// the node and the simulator given the same settings run the same filter, bit for bit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NodeSettings {
    /// Output rate, Hz.
    pub rate_hz: f64,
    /// Where the rotation centre sits on the AGV (see [`mounting_from_mm`]).
    pub mounting: Mounting,
    /// The mount's vibration beyond vision's covariance: position σ, mm.
    pub vision_vibration_mm: f64,
    /// … and yaw σ, degrees.
    pub vision_vibration_deg: f64,
    /// … measured this far from the target, m (0: the same at every distance).
    pub vision_vibration_at_m: f64,
    /// Vision's correlation in time.
    pub vision_correlation: VisionCorrelation,
    /// The estimator.
    pub estimator: EstimatorConfig,
    /// The second (back) camera's chain, if any, as the integrator writes it.
    pub back: Option<ChainSettings>,
}

/// A second camera chain's settings as an integrator writes them (the same units as
/// [`NodeSettings`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChainSettings {
    /// Where its rotation centre sits on the AGV.
    pub mounting: Mounting,
    /// Its mount's vibration beyond vision's covariance: position σ, mm.
    pub vision_vibration_mm: f64,
    /// … and yaw σ, degrees.
    pub vision_vibration_deg: f64,
    /// … measured this far from the target, m (0: the same at every distance).
    pub vision_vibration_at_m: f64,
    /// Its vision's correlation in time.
    pub vision_correlation: VisionCorrelation,
    /// The prior σ of its relation to the front chain, [mm, degrees], which the node learns
    /// online ([`RelationModel::with_prior`]; [0, 0]: not learnt).
    pub relation_sd: [f64; 2],
}

/// The covariance a mount's vibration adds, from σ in mm and degrees.
fn vibration_cov(mm: f64, deg: f64) -> Matrix3<f64> {
    let m = mm * 1e-3;
    let r = deg.to_radians();
    Matrix3::from_diagonal(&Vector3::new(m * m, m * m, r * r))
}

impl ChainSettings {
    /// The chain's configuration.
    pub fn config(&self) -> ChainConfig {
        ChainConfig {
            mounting: self.mounting,
            vision_extra_cov: vibration_cov(self.vision_vibration_mm, self.vision_vibration_deg),
            vision_vibration_at_m: self.vision_vibration_at_m,
            vision_correlation: self.vision_correlation,
            relation: RelationModel::with_prior(self.relation_sd[0], self.relation_sd[1]),
        }
    }
}

impl NodeSettings {
    /// The node's configuration.
    pub fn config(&self) -> NodeConfig {
        NodeConfig {
            estimator: self.estimator,
            mounting: self.mounting,
            output_period_ns: (1e9 / self.rate_hz).round() as u64,
            vision_extra_cov: vibration_cov(self.vision_vibration_mm, self.vision_vibration_deg),
            vision_vibration_at_m: self.vision_vibration_at_m,
            vision_correlation: self.vision_correlation,
            back: self.back.map(|b| b.config()),
        }
    }
}

impl NodeConfig {
    /// Camera `camera`'s chain (0: the front or only one), if the node has it.
    pub fn chain(&self, camera: u8) -> Option<ChainConfig> {
        match camera {
            0 => Some(ChainConfig {
                mounting: self.mounting,
                vision_extra_cov: self.vision_extra_cov,
                vision_vibration_at_m: self.vision_vibration_at_m,
                vision_correlation: self.vision_correlation,
                relation: self.back.map_or(RelationModel::default(), |b| b.relation),
            }),
            1 => self.back,
            _ => None,
        }
    }
}

/// The rotation centre `x_mm` forward and `y_mm` left of the control centre, as the node reads
/// it from its flags or a calibration file.
pub fn mounting_from_mm(x_mm: f64, y_mm: f64) -> Mounting {
    Mounting {
        rotation_centre_body_m: nalgebra::Vector2::new(x_mm / 1e3, y_mm / 1e3),
    }
}

/// Vision's errors are not independent from frame to frame: the mount's vibration moves the
/// camera slowly compared with 25 frames a second. A filter that takes every frame as
/// independent then counts the same error several times and trusts vision too much. With a
/// `share` of each frame's variance following a first-order Gauss–Markov process of time
/// constant `tau_s` (measure both with the AGV standing: the autocorrelation of `vision/pose`),
/// each frame's covariance is multiplied by the factor that makes a run of frames carry the
/// information it really does: `(1 − share) + share·(1 + φ)/(1 − φ)`, `φ = exp(−Δt/τ)` for
/// frames Δt apart. The default (share 0) leaves covariances as they are.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct VisionCorrelation {
    /// Share of the variance that is correlated, 0..1.
    pub share: f64,
    /// Its correlation time, s.
    pub tau_s: f64,
}

impl VisionCorrelation {
    /// The covariance factor for frames `interval_s` apart (1 without correlation, or for a
    /// frame after a gap of many τ, or for an interval that is not positive).
    pub fn factor(&self, interval_s: f64) -> f64 {
        let share = self.share.clamp(0.0, 1.0);
        if share == 0.0 || !(self.tau_s > 0.0 && interval_s > 0.0 && interval_s.is_finite()) {
            return 1.0;
        }
        let phi = (-interval_s / self.tau_s).exp();
        (1.0 - share) + share * (1.0 + phi) / (1.0 - phi)
    }
}

/// Counters of the node.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NodeStats {
    /// Messages taken.
    pub messages: u64,
    /// Poses put out.
    pub outputs: u64,
    /// Messages the filter refused with an error.
    pub errors: u64,
    /// Vision poses taken per camera (front, back).
    pub vision_by_camera: [u64; MAX_CAMERAS],
    /// … and of those, the ones the filter took as a fix (not gated out, not unusable; a
    /// frame that started the filter counts, one it only kept as a candidate does not), as
    /// of their arrival.
    pub vision_used_by_camera: [u64; MAX_CAMERAS],
    /// Vision poses from a camera the node has no chain for, refused.
    pub unknown_camera: u64,
}

/// The node.
#[derive(Debug, Clone)]
pub struct FusionCore {
    config: NodeConfig,
    estimator: Estimator,
    previous_telegram_ns: Option<u64>,
    clock_ns: Option<u64>,
    next_output_ns: u64,
    last_vision_ns: [Option<u64>; MAX_CAMERAS],
    twist_cov_level: Option<Matrix3<f64>>,
    stats: NodeStats,
    /// With a back chain whose relation is estimated: the relation filter, and each camera's
    /// last frame the filter took and no pair has used yet (time, and the rotation centre's
    /// pose, covariance and sight as vision gave them).
    relation: Option<ChainRelation>,
    unpaired: [Option<(u64, Frame)>; MAX_CAMERAS],
}

/// Telegrams the odometry's noise level is averaged over (while moving).
const TWIST_LEVEL_TELEGRAMS: f64 = 50.0;
/// A telegram whose own covariance is this many times the level is beyond chance (a
/// 5-dof residual: χ²₅/5 > 4.1 has 0.1 % probability) and taken at its own.
const TWIST_BEYOND_LEVEL: f64 = 4.1;

impl FusionCore {
    /// A node with no estimate yet.
    pub fn new(config: NodeConfig) -> Self {
        Self {
            estimator: Estimator::new(config.estimator),
            config,
            previous_telegram_ns: None,
            clock_ns: None,
            next_output_ns: 0,
            last_vision_ns: [None; MAX_CAMERAS],
            twist_cov_level: None,
            stats: NodeStats::default(),
            relation: config.back.filter(|b| b.relation.enabled()).map(|b| {
                ChainRelation::new(
                    b.relation,
                    config.mounting.rotation_centre_body_m,
                    b.mounting.rotation_centre_body_m,
                )
            }),
            unpaired: [None; MAX_CAMERAS],
        }
    }

    /// The relation between the chains as estimated so far (two cameras, relation estimated).
    pub fn chain_relation(&self) -> Option<RelationEstimate> {
        self.relation.map(|r| r.estimate())
    }

    /// A frame of `camera` the filter took (its rotation centre's pose and covariance as
    /// vision gave them): paired with the other camera's last unpaired one if their exposures
    /// are close enough, the pair goes to the relation filter.
    fn pair(&mut self, camera: usize, t_ns: u64, frame: Frame) {
        let Some(relation) = self.relation.as_mut() else {
            return;
        };
        let other = 1 - camera;
        let within = (relation.model().pair_within_s * 1e9) as u64;
        match self.unpaired[other] {
            Some((t_o, frame_o)) if t_o.abs_diff(t_ns) <= within => {
                let ((tf, front), (tb, back)) = if camera == 0 {
                    ((t_ns, frame), (t_o, frame_o))
                } else {
                    ((t_o, frame_o), (t_ns, frame))
                };
                if let Some(motion) = self.estimator.motion(tf, tb) {
                    relation.update(t_ns.max(t_o), &front, &back, &motion);
                }
                self.unpaired = [None; MAX_CAMERAS];
            }
            _ => self.unpaired[camera] = Some((t_ns, frame)),
        }
    }

    /// Counters.
    pub fn stats(&self) -> NodeStats {
        self.stats
    }

    /// The estimator's counters.
    pub fn estimator(&self) -> &Estimator {
        &self.estimator
    }

    /// Takes a message; returns a pose when one is due (none before the first vision fix).
    pub fn push(&mut self, m: Message) -> Result<Option<Estimate>, FilterError> {
        self.stats.messages += 1;
        let (t_event, input, clock) = match m {
            Message::Twist {
                t_ns,
                twist,
                cov,
                slip,
            } => {
                // Refuse to go back in time for a telegram older than the last one.
                let start = match self.previous_telegram_ns {
                    Some(p) if p < t_ns => p,
                    _ => t_ns,
                };
                self.previous_telegram_ns =
                    Some(self.previous_telegram_ns.map_or(t_ns, |p| p.max(t_ns)));
                // The odometry's noise, measured online: each telegram's covariance comes from
                // its own five-dof residual and scatters; the level averaged over the run is
                // the better measure, unless this telegram's is beyond chance (a re-steer, a
                // slip), which is then taken as it is.
                // A covariance that is no covariance (not finite, not symmetric positive
                // semi-definite) makes the twist unusable: refused and counted.
                let psd = cov.iter().all(|v| v.is_finite())
                    && (cov - cov.transpose()).abs().max() <= 1e-12 * cov.abs().max()
                    && (cov + Matrix3::identity() * 1e-18).cholesky().is_some();
                if !psd {
                    self.stats.errors += 1;
                    return Ok(None);
                }
                let cov = if twist == Twist::default() {
                    cov
                } else {
                    let level = self.twist_cov_level.get_or_insert(cov);
                    if cov.trace() > TWIST_BEYOND_LEVEL * level.trace() {
                        // Beyond chance: taken at its own, and kept out of the level.
                        cov
                    } else {
                        *level += (cov - *level) / TWIST_LEVEL_TELEGRAMS;
                        *level
                    }
                };
                let odometry = Odometry {
                    twist,
                    cov,
                    interval_s: (t_ns - start) as f64 * 1e-9,
                    slip,
                };
                (start, Input::Twist(odometry), Some(t_ns))
            }
            Message::YawRate { t_ns, omega_radps } => {
                (t_ns, Input::YawRate(omega_radps), Some(t_ns))
            }
            Message::Vision {
                t_ns,
                camera,
                pose,
                cov,
                sight,
            } => {
                let Some(chain) = self.config.chain(camera) else {
                    self.stats.unknown_camera += 1;
                    return Ok(None);
                };
                let c = usize::from(camera);
                // Each camera's frames are correlated with that camera's frames only.
                let interval_s = self.last_vision_ns[c]
                    .map_or(f64::INFINITY, |p| t_ns.abs_diff(p) as f64 * 1e-9);
                self.last_vision_ns[c] = Some(t_ns);
                let factor = chain.vision_correlation.factor(interval_s);
                let extra =
                    vibration_at(&chain.vision_extra_cov, chain.vision_vibration_at_m, sight);
                let rc_cov = (cov + extra) * factor;
                let rc = pose;
                let (pose, cov) = chain.mounting.to_control_centre(&rc, &rc_cov);
                // Moved by the chain's share of the relation between the chains, if estimated.
                let (fused, fused_cov) = match &self.relation {
                    Some(r) => r.correct(camera, &pose, &cov, sight),
                    None => (pose, cov),
                };
                self.stats.vision_by_camera[c] += 1;
                match self.estimator.add(
                    t_ns,
                    Input::Vision {
                        pose: fused,
                        cov: fused_cov,
                    },
                ) {
                    Ok(used) => {
                        self.stats.vision_used_by_camera[c] += u64::from(used);
                        if used {
                            let frame = Frame {
                                pose: rc,
                                cov: rc_cov,
                                sight,
                            };
                            self.pair(c, t_ns, frame);
                        }
                    }
                    Err(e) => {
                        self.stats.errors += 1;
                        return Err(e);
                    }
                }
                return Ok(None);
            }
            Message::SetPose { t_ns, pose, cov } => (t_ns, Input::SetPose { pose, cov }, None),
        };
        if let Err(e) = self.estimator.add(t_event, input) {
            self.stats.errors += 1;
            return Err(e);
        }
        let Some(c) = clock else {
            return Ok(None);
        };
        let now = self.clock_ns.map_or(c, |k| k.max(c));
        self.clock_ns = Some(now);
        if now < self.next_output_ns {
            return Ok(None);
        }
        let period = self.config.output_period_ns;
        self.next_output_ns = match now.checked_div(period) {
            Some(k) => (k + 1) * period,
            None => now + 1,
        };
        let e = self.estimator.estimate(now)?;
        if e.validity == crate::estimator::Validity::Initialising {
            return Ok(None);
        }
        self.stats.outputs += 1;
        Ok(Some(e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector2;

    fn config(period_ns: u64) -> NodeConfig {
        NodeConfig {
            estimator: EstimatorConfig {
                init_frames: 1,
                ..EstimatorConfig::default()
            },
            mounting: Mounting::forward(2.0),
            output_period_ns: period_ns,
            vision_extra_cov: Matrix3::zeros(),
            vision_vibration_at_m: 0.0,
            vision_correlation: VisionCorrelation::default(),
            back: None,
        }
    }

    #[test]
    fn correlated_vision_counts_for_less() {
        let c = VisionCorrelation {
            share: 0.5,
            tau_s: 0.1,
        };
        // 25 Hz: φ = e^−0.4, half the variance counts (1 + φ)/(1 − φ) ≈ 5.06 times.
        let phi = (-0.4f64).exp();
        assert!((c.factor(0.04) - (0.5 + 0.5 * (1.0 + phi) / (1.0 - phi))).abs() < 1e-12);
        assert!((c.factor(0.04) - 3.03).abs() < 0.01);
        // Frames far apart are independent; no correlation, or no interval, changes nothing.
        assert!((c.factor(5.0) - 1.0).abs() < 1e-12);
        assert_eq!(VisionCorrelation::default().factor(0.04), 1.0);
        assert_eq!(c.factor(0.0), 1.0);
        assert_eq!(c.factor(f64::INFINITY), 1.0);
        // Fully correlated at 5 Hz (the paper's rate): 1.31.
        let full = VisionCorrelation { share: 1.0, ..c };
        assert!((full.factor(0.2) - 1.313).abs() < 1e-3);
    }

    /// One axis of the filter at steady state: a random walk `x` (variance `q` per frame),
    /// seen every frame with an error that is white (`sw2`) plus a first-order Gauss–Markov
    /// vibration (`sv2`, `phi` from frame to frame). Returns the true variance of the error
    /// of a Kalman filter that takes each frame as independent with variance `r`, and the
    /// variance the filter itself claims.
    fn as_independent(q: f64, r: f64, sw2: f64, sv2: f64, phi: f64) -> (f64, f64) {
        let mut p = r;
        for _ in 0..20_000 {
            let m = p + q;
            p = m * r / (m + r);
        }
        let k = (p + q) / (p + q + r);
        // The error e = x − x̂ and the vibration b evolve together: e' = (1−k)(e + w) −
        // k(φb + u) − kn, b' = φb + u, with w, u, n the three noises.
        let a = nalgebra::Matrix2::new(1.0 - k, -k * phi, 0.0, phi);
        let b = nalgebra::Matrix2x3::new(1.0 - k, -k, -k, 0.0, 1.0, 0.0);
        let noise = Matrix3::from_diagonal(&Vector3::new(q, sv2 * (1.0 - phi * phi), sw2));
        let n = b * noise * b.transpose();
        let mut s = nalgebra::Matrix2::zeros();
        for _ in 0..20_000 {
            s = a * s * a.transpose() + n;
        }
        (s[(0, 0)], p)
    }

    /// The same axis under the optimal filter, which carries the vibration as a second state
    /// (Bryson–Henrikson): its error variance, the least any filter can reach.
    fn vibration_as_a_state(q: f64, sw2: f64, sv2: f64, phi: f64) -> f64 {
        let f = nalgebra::Matrix2::new(1.0, 0.0, 0.0, phi);
        let qm = nalgebra::Matrix2::new(q, 0.0, 0.0, sv2 * (1.0 - phi * phi));
        let h = nalgebra::RowVector2::new(1.0, 1.0);
        let mut p = nalgebra::Matrix2::new(1.0, 0.0, 0.0, sv2);
        for _ in 0..20_000 {
            let m = f * p * f.transpose() + qm;
            let k = m * h.transpose() / ((h * m * h.transpose())[(0, 0)] + sw2);
            p = (nalgebra::Matrix2::identity() - k * h) * m;
        }
        p[(0, 0)]
    }

    #[test]
    fn the_correlation_factor_is_as_good_as_carrying_the_vibration_as_a_state() {
        // The depth axis at 9 m: 12 mm per frame at 25 Hz, half of it vibration of 0.1 s, and
        // the estimator's 1 mm/√s of process noise.
        let dt = 0.04;
        let q = 1e-6 * dt;
        let sigma2 = 0.012f64.powi(2);
        let c = VisionCorrelation {
            share: 0.5,
            tau_s: 0.1,
        };
        let phi = (-dt / c.tau_s).exp();
        let (sw2, sv2) = (sigma2 * (1.0 - c.share), sigma2 * c.share);
        let best = vibration_as_a_state(q, sw2, sv2, phi).sqrt();
        let (inflated, inflated_claim) = as_independent(q, sigma2 * c.factor(dt), sw2, sv2, phi);
        let (white, white_claim) = as_independent(q, sigma2, sw2, sv2, phi);
        let (inflated, inflated_claim) = (inflated.sqrt(), inflated_claim.sqrt());
        let (white, white_claim) = (white.sqrt(), white_claim.sqrt());
        eprintln!(
            "error sd, mm: optimal {:.3}; factor {:.3} (claims {:.3}); white {:.3} (claims {:.3})",
            best * 1e3,
            inflated * 1e3,
            inflated_claim * 1e3,
            white * 1e3,
            white_claim * 1e3
        );
        // The factor loses less than 1 % against the optimal filter, and says what it does.
        assert!(inflated >= best && inflated < 1.01 * best);
        assert!((inflated_claim / inflated - 1.0).abs() < 0.02);
        // Taking the frames as independent loses more, and claims a third less than it does.
        assert!(white > 1.05 * best);
        assert!(white_claim < 0.75 * white);
    }

    #[test]
    fn a_sight_is_the_distance_view_angle_and_bearing_from_the_target() {
        let t = crate::handover::Placement {
            id: 3,
            centre_m: nalgebra::Vector2::new(12.0, 10.0),
            normal_rad: -std::f64::consts::FRAC_PI_2,
        };
        // 6 m straight out along the normal (−y), then 6 m out and 6 m to the side.
        let s = Sight::of(&t, &nalgebra::Vector2::new(12.0, 4.0));
        assert!((s.distance_m - 6.0).abs() < 1e-12 && s.view_rad.abs() < 1e-12);
        assert!((s.bearing_rad + std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        let s = Sight::of(&t, &nalgebra::Vector2::new(18.0, 4.0));
        assert!((s.distance_m - 72f64.sqrt()).abs() < 1e-12);
        assert!((s.view_rad - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
        assert!((s.bearing_rad + std::f64::consts::FRAC_PI_4).abs() < 1e-12);
    }

    #[test]
    fn the_vibration_grows_with_the_distance_it_is_seen_from_as_eq_11_does() {
        // 1 mm (x and y) and 0.01° measured 6 m from the target, head-on.
        let extra = vibration_cov(1.0, 0.01);
        let at = |d: f64, a: f64, bearing: f64| {
            vibration_at(
                &extra,
                6.0,
                Some(Sight {
                    distance_m: d,
                    view_rad: a,
                    bearing_rad: bearing,
                }),
            )
        };
        // Eq. 11's variances with the paper's constants, written out independently.
        let qx = |d: f64, a: f64| {
            -0.05373 + 18.2 * (d - 12.29f64).exp() * (10.0 * a.cos().abs() + a.sin().abs())
        };
        let qy = |d: f64, a: f64| {
            -0.01638 + 1.095 * (d - 9.598f64).exp() * (a.cos().abs() + 10.0 * a.sin().abs())
        };
        // The line of sight along +x: the ellipse's major axis is x.
        let here = at(6.0, 0.0, 0.0);
        // Where it was measured, the mean variance is what was measured, shaped as Eq. 11.
        let mean = 0.5 * (here[(0, 0)] + here[(1, 1)]);
        assert!((mean - 1e-6).abs() < 1e-15, "{mean}");
        let ratio = here[(0, 0)] / here[(1, 1)];
        assert!((ratio / (qx(6.0, 0.0) / qy(6.0, 0.0)) - 1.0).abs() < 1e-9);
        // At 9.4 m head-on the variances are Eq. 11's at 9.4 m in the same measure.
        let far = at(9.4, 0.0, 0.0);
        let per = 2e-6 / (qx(6.0, 0.0) + qy(6.0, 0.0));
        assert!((far[(0, 0)] / (per * qx(9.4, 0.0)) - 1.0).abs() < 1e-9);
        assert!((far[(1, 1)] / (per * qy(9.4, 0.0)) - 1.0).abs() < 1e-9);
        // About 8 mm along the line of sight there (1 mm at 6 m is 1.4 mm along it).
        assert!(
            (far[(0, 0)].sqrt() - 8.2e-3).abs() < 0.2e-3,
            "{}",
            far[(0, 0)].sqrt()
        );
        // Turned with the line of sight: along +y the axes swap.
        let turned = at(9.4, 0.0, std::f64::consts::FRAC_PI_2);
        assert!((turned[(1, 1)] - far[(0, 0)]).abs() < 1e-15);
        assert!((turned[(0, 0)] - far[(1, 1)]).abs() < 1e-15);
        // Off the normal the lateral axis grows (Eq. 11's 10·|sin α|).
        let off = at(9.4, 0.6, 0.0);
        assert!(off[(1, 1)] > 4.0 * far[(1, 1)]);
        // Yaw ∝ distance.
        assert!((far[(2, 2)].sqrt() - 0.01f64.to_radians() * 9.4 / 6.0).abs() < 1e-12);
        // Nearer than the standstill it keeps the standstill's size.
        assert_eq!(at(3.0, 0.0, 0.0), here);
        // Anchored elsewhere: measured at 8 m, a frame at 9.4 m gets Eq. 11's growth from 8 m.
        let from_8 = vibration_at(
            &extra,
            8.0,
            Some(Sight {
                distance_m: 9.4,
                view_rad: 0.0,
                bearing_rad: 0.0,
            }),
        );
        let per_8 = 2e-6 / (qx(8.0, 0.0) + qy(8.0, 0.0));
        assert!((from_8[(0, 0)] / (per_8 * qx(9.4, 0.0)) - 1.0).abs() < 1e-9);
        assert!((from_8[(1, 1)] / (per_8 * qy(9.4, 0.0)) - 1.0).abs() < 1e-9);
        // A sight absurdly far (a placement typed in mm) overflows Eq. 11: the extra as given.
        assert_eq!(at(2000.0, 0.0, 0.0), extra);
        // Without a sight, or measured nowhere (0), the extra is as given.
        assert_eq!(vibration_at(&extra, 6.0, None), extra);
        let sight = Some(Sight {
            distance_m: 9.4,
            view_rad: 0.0,
            bearing_rad: 0.0,
        });
        assert_eq!(vibration_at(&extra, 0.0, sight), extra);
        let nan = Some(Sight {
            distance_m: f64::NAN,
            view_rad: 0.0,
            bearing_rad: 0.0,
        });
        assert_eq!(vibration_at(&extra, 6.0, nan), extra);
    }

    #[test]
    fn each_camera_is_carried_by_its_own_chain_and_counted() {
        // The front rotation centre 2 m ahead, the back one 3 m behind, each with its own
        // vibration; the AGV at (10, 5) facing +y.
        let back = ChainSettings {
            mounting: mounting_from_mm(-3000.0, 0.0),
            vision_vibration_mm: 1.0,
            vision_vibration_deg: 0.0,
            vision_vibration_at_m: 0.0,
            vision_correlation: VisionCorrelation::default(),
            relation_sd: crate::relation::DEFAULT_PRIOR_SD,
        };
        let mut c = config(0);
        c.back = Some(back.config());
        assert_eq!(c.chain(1).unwrap().vision_extra_cov[(0, 0)], 1e-6);
        assert!(c.chain(2).is_none());
        let half_pi = std::f64::consts::FRAC_PI_2;
        let cov = Matrix3::identity() * 1e-6;
        let front = |t_ns| Message::Vision {
            t_ns,
            camera: 0,
            pose: Vector3::new(10.0, 7.0, half_pi),
            cov,
            sight: None,
        };
        let rear = |t_ns| Message::Vision {
            t_ns,
            camera: 1,
            pose: Vector3::new(10.0, 2.0, half_pi),
            cov,
            sight: None,
        };
        let mut n = FusionCore::new(c);
        for k in 0..5u64 {
            n.push(front(k * 40_000_000)).unwrap();
            n.push(rear(k * 40_000_000 + 20_000_000)).unwrap();
        }
        // A third camera is no camera of this AGV: refused, not fused.
        n.push(Message::Vision {
            t_ns: 300_000_000,
            camera: 2,
            pose: Vector3::new(10.0, 7.0, half_pi),
            cov,
            sight: None,
        })
        .unwrap();
        let e = n
            .push(Message::YawRate {
                t_ns: 300_000_000,
                omega_radps: 0.0,
            })
            .unwrap()
            .unwrap();
        // Both cameras put the control centre at (10, 5): the two chains agree.
        assert!(
            (e.pose - Vector3::new(10.0, 5.0, half_pi)).norm() < 1e-9,
            "{}",
            e.pose
        );
        let s = n.stats();
        assert_eq!(s.vision_by_camera, [5, 5]);
        assert_eq!(s.vision_used_by_camera, [5, 5]);
        assert_eq!(s.unknown_camera, 1);
        // Without a back chain, camera 1 is refused.
        let mut single = FusionCore::new(config(0));
        single.push(rear(0)).unwrap();
        assert_eq!(single.stats().unknown_camera, 1);
        assert_eq!(single.stats().vision_by_camera, [0, 0]);
        // A back camera's pose that disagrees with the front one by 0.5 m is gated out and
        // not counted as used.
        n.push(Message::Vision {
            t_ns: 320_000_000,
            camera: 1,
            pose: Vector3::new(10.5, 2.0, half_pi),
            cov,
            sight: None,
        })
        .unwrap();
        assert_eq!(n.stats().vision_by_camera, [5, 6]);
        assert_eq!(n.stats().vision_used_by_camera, [5, 5]);
    }

    /// [`config`] with a back chain 3 m behind the control centre, without vibration, its
    /// relation to the front one learnt as `relation` says.
    fn with_back(relation: RelationModel) -> NodeConfig {
        let mut c = config(0);
        c.back = Some(ChainConfig {
            mounting: mounting_from_mm(-3000.0, 0.0),
            vision_extra_cov: Matrix3::zeros(),
            vision_vibration_at_m: 0.0,
            vision_correlation: VisionCorrelation::default(),
            relation,
        });
        c
    }

    /// The back chain's rotation centre is 1.5 mm further back and 0.8 mm further left than its
    /// calibration says: the node learns the difference from the pairs of frames, takes half
    /// of it out of each chain, and reports it; with the relation off it does neither.
    #[test]
    fn the_node_learns_what_the_two_chains_disagree_by() {
        let half_pi = std::f64::consts::FRAC_PI_2;
        let cov = Matrix3::from_diagonal(&Vector3::new(1e-7, 1e-7, 1e-9));
        let built = Vector2::new(-3.0015, 0.0008);
        // The AGV at (10, 5) facing +y; the rotation centres where they are.
        let cc = Vector3::new(10.0, 5.0, half_pi);
        let at = |r: Vector2<f64>, k: u64, i: u64| {
            let o = nalgebra::Rotation2::new(half_pi) * r;
            // White, 0.3 mm: as the covariance says.
            let n = |j: u64| crate::relation::test_noise(k * 4 + i, j) * 0.3e-3;
            Vector3::new(10.0 + o[0] + n(0), 5.0 + o[1] + n(1), half_pi)
        };
        let run = |relation: RelationModel| {
            let mut n = FusionCore::new(with_back(relation));
            // The poses of the last 2 s.
            let mut last = Vec::new();
            // 16 s of both cameras, then 4 s of the front one alone (the back one blocked).
            for k in 0..500u64 {
                for (camera, r, dt) in [(0, Vector2::new(2.0, 0.0), 0), (1, built, 20_000_000)] {
                    if camera == 1 && k >= 400 {
                        continue;
                    }
                    let t_ns = k * 40_000_000 + dt;
                    let pose = at(r, k, u64::from(camera));
                    n.push(Message::Vision {
                        t_ns,
                        camera,
                        pose,
                        cov,
                        sight: None,
                    })
                    .unwrap();
                    let e = n.push(Message::YawRate {
                        t_ns,
                        omega_radps: 0.0,
                    });
                    if let (Some(e), true) = (e.unwrap(), k >= 450) {
                        last.push(e.pose.fixed_rows::<2>(0) - cc.fixed_rows::<2>(0));
                    }
                }
            }
            let mean = last.iter().sum::<Vector2<f64>>() / last.len() as f64;
            (n.chain_relation(), mean)
        };
        let (rel, e) = run(RelationModel::default());
        let rel = rel.unwrap();
        assert_eq!(rel.pairs, 400);
        // A rotation centre 1.5 mm further back than calibrated puts the control centre 1.5 mm
        // further back: back minus front is (-1.5, +0.8) mm.
        for (k, want) in [(0, -1.5e-3), (1, 0.8e-3)] {
            assert!(
                (rel.d[k] - want).abs() < 3.0 * rel.sd[k] && rel.sd[k] < 0.2e-3,
                "axis {k}: {} ± {}",
                rel.d[k],
                rel.sd[k]
            );
        }
        // After 2–4 s of the front camera alone the pose still sits (on average over those 2 s)
        // at the mean of the two chains' errors, where both had put it: half of d, in the world
        // (the AGV faces +y: its x is the world's y).
        let mean = Vector2::new(-0.4e-3, -0.75e-3);
        assert!((e - mean).norm() < 0.15e-3, "{e} against {mean}");
        // Not learnt, the pose follows whichever chain it sees, and moves off the mean towards
        // the front one's (here exact) once the back camera is gone.
        let (none, alone) = run(RelationModel::with_prior(0.0, 0.0));
        assert!(none.is_none());
        assert!((alone - mean).norm() > 0.3e-3, "{alone}");
        assert!(alone.norm() < e.norm() - 0.2e-3, "{alone} {e}");
    }

    proptest::proptest! {
        /// Two cameras' frames of any finite values (absurd poses, covariances, sights; a
        /// camera the node has no chain for), interleaved with odometry: nothing panics, every
        /// pose put out is finite or flagged, and the relation the node reports is finite.
        #[test]
        fn any_frames_of_two_cameras_leave_every_number_finite(
            frames in proptest::collection::vec(
                (
                    0u8..3,
                    proptest::array::uniform3(-1e6f64..1e6),
                    proptest::array::uniform3(1e-12f64..1e3),
                    proptest::option::of((0.0f64..1e9, -10.0f64..10.0)),
                    0u64..60_000_000,
                ),
                1..120,
            )
        ) {
            let mut n = FusionCore::new(with_back(RelationModel::default()));
            let mut t_ns = 0u64;
            for (camera, pose, var, sight, dt) in frames {
                t_ns += dt;
                let sight = sight.map(|(distance_m, bearing_rad)| Sight {
                    distance_m,
                    view_rad: 0.0,
                    bearing_rad,
                });
                let _ = n.push(Message::Vision {
                    t_ns,
                    camera,
                    pose: Vector3::from(pose),
                    cov: Matrix3::from_diagonal(&Vector3::from(var)),
                    sight,
                });
                let twist = Message::Twist {
                    t_ns: t_ns + 1,
                    twist: Twist { vx_mps: 0.3, vy_mps: 0.0, omega_radps: 0.01 },
                    cov: Matrix3::identity() * 1e-4,
                    slip: false,
                };
                if let Ok(Some(e)) = n.push(twist) {
                    let finite = e.pose.iter().chain(e.cov.iter()).all(|v| v.is_finite());
                    proptest::prop_assert!(finite || !e.validity.is_valid(), "{e:?}");
                }
                t_ns += 1;
            }
            if let Some(r) = n.chain_relation() {
                let all = r.d.iter().chain(r.sd.iter()).copied().chain(
                    r.range_scale.iter().chain(r.bearing_rad.iter()).flat_map(|(a, b)| [*a, *b]),
                );
                for v in all {
                    proptest::prop_assert!(v.is_finite(), "{r:?}");
                }
            }
        }
    }

    /// The position variance after `frames` (time ns, camera) of one pose, all of the rotation
    /// centre 2 m ahead of a control centre at the origin, on a node configured by `c`.
    fn variance_after(c: NodeConfig, frames: &[(u64, u8)]) -> f64 {
        let mut n = FusionCore::new(c);
        for &(t_ns, camera) in frames {
            n.push(Message::Vision {
                t_ns,
                camera,
                pose: Vector3::new(2.0, 0.0, 0.0),
                cov: Matrix3::identity() * 1e-6,
                sight: None,
            })
            .unwrap();
        }
        let last = frames.last().map_or(0, |f| f.0);
        let e = n
            .push(Message::YawRate {
                t_ns: last,
                omega_radps: 0.0,
            })
            .unwrap()
            .unwrap();
        e.cov[(0, 0)] + e.cov[(1, 1)]
    }

    #[test]
    fn each_camera_is_decorrelated_against_its_own_frames_and_weighed_with_its_own_vibration() {
        let correlated = VisionCorrelation {
            share: 1.0,
            tau_s: 1.0,
        };
        let chain = ChainConfig {
            mounting: Mounting::forward(2.0),
            vision_extra_cov: Matrix3::zeros(),
            vision_vibration_at_m: 0.0,
            vision_correlation: correlated,
            // Off: this is about each chain's own noise, not what the two disagree by.
            relation: RelationModel::with_prior(0.0, 0.0),
        };
        let mut c = config(0);
        c.vision_correlation = correlated;
        c.back = Some(chain);
        // Frames every 20 ms, alternating cameras: each camera's are 40 ms apart and count
        // for more than the same frames 20 ms apart from one camera.
        let alternating: Vec<(u64, u8)> = (0..20u64)
            .map(|k| (k * 20_000_000, (k % 2) as u8))
            .collect();
        let one: Vec<(u64, u8)> = alternating.iter().map(|&(t, _)| (t, 0)).collect();
        let two_cameras = variance_after(c, &alternating);
        let one_camera = variance_after(c, &one);
        assert!(
            two_cameras < 0.8 * one_camera,
            "{two_cameras} vs {one_camera}"
        );
        // The back chain's vibration is added to the back camera's frames, not the front's.
        let shaky = NodeConfig {
            back: Some(ChainConfig {
                vision_extra_cov: Matrix3::identity() * 25e-6,
                ..chain
            }),
            ..c
        };
        let back_only: Vec<(u64, u8)> = (0..10u64).map(|k| (k * 40_000_000, 1)).collect();
        let front_only: Vec<(u64, u8)> = back_only.iter().map(|&(t, _)| (t, 0)).collect();
        assert!(variance_after(shaky, &back_only) > 2.0 * variance_after(c, &back_only));
        assert_eq!(
            variance_after(shaky, &front_only),
            variance_after(c, &front_only)
        );
    }

    #[test]
    fn outputs_come_at_the_period_of_message_time_and_describe_the_control_centre() {
        let mut n = FusionCore::new(config(100_000_000));
        let cov = Matrix3::identity() * 1e-6;
        // The rotation centre 2 m ahead of a control centre at the origin facing +y.
        let half_pi = std::f64::consts::FRAC_PI_2;
        n.push(Message::Vision {
            t_ns: 0,
            camera: 0,
            pose: Vector3::new(0.0, 2.0, half_pi),
            cov,
            sight: None,
        })
        .unwrap();
        let mut outs = Vec::new();
        for k in 1..=60u64 {
            let t_ns = k * 1_000_000_000 / 60;
            if let Some(e) = n
                .push(Message::YawRate {
                    t_ns,
                    omega_radps: 0.0,
                })
                .unwrap()
            {
                outs.push(e);
            }
        }
        // One second of IMU at 60 Hz: the first sample, then one at each 0.1 s to 1 s.
        assert_eq!(outs.len(), 11);
        let times: Vec<u64> = outs.iter().map(|e| e.t_ns).collect();
        assert_eq!(
            times[1..],
            (1..=10).map(|k| k * 100_000_000).collect::<Vec<_>>()[..]
        );
        assert!(outs.iter().all(|e| e.pose.fixed_rows::<2>(0).norm() < 1e-9));
        assert!((outs[0].pose[2] - half_pi).abs() < 1e-12);
    }

    /// A node whose first fix puts the control centre at the origin (rotation centre 2 m ahead).
    fn started_at_origin() -> FusionCore {
        let mut n = FusionCore::new(config(0));
        n.push(Message::Vision {
            t_ns: 0,
            camera: 0,
            pose: Vector3::new(2.0, 0.0, 0.0),
            cov: Matrix3::identity() * 1e-8,
            sight: None,
        })
        .unwrap();
        n
    }

    #[test]
    fn a_telegrams_twist_covers_the_interval_before_it() {
        // Telegrams at 0 and 0.1 s, the second saying 1 m/s: the AGV moved 0.1 m by 0.1 s.
        let mut n = started_at_origin();
        let v = |vx| Twist {
            vx_mps: vx,
            ..Twist::default()
        };
        n.push(Message::Twist {
            t_ns: 0,
            twist: v(0.0),
            cov: Matrix3::zeros(),
            slip: false,
        })
        .unwrap();
        let e = n
            .push(Message::Twist {
                t_ns: 100_000_000,
                twist: v(1.0),
                cov: Matrix3::zeros(),
                slip: false,
            })
            .unwrap()
            .unwrap();
        assert!((e.pose[0] - 0.1).abs() < 1e-6, "{}", e.pose);
    }

    #[test]
    fn a_twist_covariance_that_is_no_covariance_is_refused_and_counted() {
        let mut n = started_at_origin();
        let twist = Twist {
            vx_mps: 0.3,
            ..Twist::default()
        };
        let bad = [
            Matrix3::identity() * -1e-4,
            Matrix3::new(1e-4, 5e-4, 0.0, 5e-4, 1e-4, 0.0, 0.0, 0.0, 1e-6),
            Matrix3::new(1e-4, 1e-5, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-6),
            Matrix3::identity() * f64::NAN,
        ];
        for (k, cov) in bad.into_iter().enumerate() {
            let out = n.push(Message::Twist {
                t_ns: (k as u64 + 1) * 100_000_000,
                twist,
                cov,
                slip: false,
            });
            assert!(matches!(out, Ok(None)), "{k}: {out:?}");
        }
        assert_eq!(n.stats().errors, 4);
        // A good one afterwards works, and the estimate is finite.
        let e = n
            .push(Message::Twist {
                t_ns: 600_000_000,
                twist,
                cov: Matrix3::identity() * 1e-5,
                slip: false,
            })
            .unwrap()
            .unwrap();
        assert!(e.pose.iter().chain(e.cov.iter()).all(|v| v.is_finite()));
    }
}
