//! The paper's own fusion (§2.4), implemented as it describes it, as the baseline agvloc is
//! measured against: an SR-CDKF stepping at the odometry's 10 Hz with the odometry's velocity
//! and the IMU's yaw rate as input, corrected by the newest vision frame — raw (the paper's
//! "traditional SR-CDKF") or optimised by VLPO over the last frames (the paper's method).
//!
//! How the paper is read (see `docs/accuracy.md`): vision is processed at 5 Hz and is 0.2 s
//! old when it is ready. "The latest frame is not the current frame" — the paper carries the
//! latest (optimised) frame, transferred to the control centre, to the present with the
//! odometry since its exposure, and uses that as the measurement at the present step. Process
//! and measurement noise are the paper's `R_w = R_n = diag{2 mm, 2 mm, 0.002 rad}` (standard
//! deviations per 0.1 s step), whatever the distance; VLPO weights each frame by the
//! covariance vision reports for it (the paper's Σ_vo) and the odometry between frames by
//! `R_w` per step.

use crate::kinematics::Twist;
use crate::node::VisionCorrelation;
use crate::sr_cdkf::{FilterError, SrCdkf};
use crate::twist_log::{compose, TwistLog};
use crate::vlpo::{Frame, Vlpo, VlpoConfig};
use nalgebra::{Matrix3, Vector3};
use std::collections::VecDeque;

/// A pose `[x, y, θ]` and its covariance.
pub type PoseCov = (Vector3<f64>, Matrix3<f64>);

/// How the filter weighs a vision frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum VisionNoise {
    /// The paper's fixed `R_n`: standard deviations (m, m, rad), whatever the distance.
    Fixed([f64; 3]),
    /// The covariance vision reports for the frame, inflated for vision's correlation in time
    /// (as agvloc's node does).
    Reported(VisionCorrelation),
}

/// Settings of the paper's fusion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PaperConfig {
    /// Pre-optimise vision by VLPO (the paper's method) or use the raw frame (its baseline).
    pub use_vlpo: bool,
    /// Frames in the VLPO window.
    pub window: usize,
    /// The filter's step, seconds: process noise is given per step.
    pub step_s: f64,
    /// Process noise `R_w`, standard deviations per step (m, m, rad).
    pub process_sd: [f64; 3],
    /// Further position noise per step, as a fraction of the distance moved in it (the
    /// odometry's scale uncertainty; 0 in the paper).
    pub process_speed_fraction: f64,
    /// Measurement noise `R_n`.
    pub vision: VisionNoise,
    /// A telegram's speeds are the mean over the cycle before it (the PLC's definition,
    /// `docs/protocols.md`): the filter step from the previous telegram to this one uses
    /// them. False: the paper read literally, the speeds drive the step after the telegram.
    pub speeds_over_previous_cycle: bool,
    /// Time constant of a gyro-bias estimate learnt while the wheels stand still, s (0: none,
    /// as in the paper).
    pub gyro_bias_tau_s: f64,
    /// Squared Mahalanobis distance beyond which a frame is refused (∞: the paper has no gate).
    /// After a second without an accepted frame the next one is taken ungated (no lock-out).
    pub gate_chi2: f64,
    /// Added to every reported vision covariance (the mount's measured vibration; used with
    /// [`VisionNoise::Reported`]).
    pub vision_extra_cov: Matrix3<f64>,
    /// The distance from the target that vibration was measured at, m: a frame given with its
    /// sight gets it grown to that sight as agvloc's node does
    /// ([`crate::node::vibration_at`]); 0: the same at every distance.
    pub vision_vibration_at_m: f64,
    /// With [`VisionNoise::Reported`], a back camera's correlation, added vibration and where
    /// that was measured (its own chain's, measured as the front one's), for frames given to
    /// [`PaperFusion::on_camera_vision`] as camera 1; `None`: the front camera's.
    pub back_vision: Option<(crate::node::VisionCorrelation, Matrix3<f64>, f64)>,
}

impl Default for PaperConfig {
    fn default() -> Self {
        Self {
            use_vlpo: true,
            window: 10,
            step_s: 0.1,
            process_sd: [0.002, 0.002, 0.002],
            process_speed_fraction: 0.0,
            vision: VisionNoise::Fixed([0.002, 0.002, 0.002]),
            speeds_over_previous_cycle: true,
            gyro_bias_tau_s: 0.0,
            gate_chi2: f64::INFINITY,
            vision_extra_cov: Matrix3::zeros(),
            vision_vibration_at_m: 0.0,
            back_vision: None,
        }
    }
}

/// The paper's fusion. Feed it in arrival order; it steps on every odometry message.
#[derive(Debug)]
pub struct PaperFusion {
    config: PaperConfig,
    filter: Option<SrCdkf<3>>,
    log: TwistLog,
    last_step_ns: Option<u64>,
    odometry: Twist,
    imu_rate: Option<(u64, f64)>,
    gyro_bias: f64,
    window: VecDeque<(u64, Vector3<f64>, Matrix3<f64>)>,
    /// Each camera's last frame (front, back).
    last_vision_ns: [Option<u64>; 2],
    pending: Option<(u64, Vector3<f64>, Matrix3<f64>)>,
    last_accepted_ns: Option<u64>,
    vlpo: Vlpo,
}

fn diag(sd: [f64; 3], scale: f64) -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(sd[0], sd[1], sd[2])) * scale
}

impl PaperFusion {
    /// A filter with no estimate yet.
    pub fn new(config: PaperConfig) -> Self {
        Self {
            config,
            filter: None,
            log: TwistLog::new(5.0),
            last_step_ns: None,
            odometry: Twist::default(),
            imu_rate: None,
            gyro_bias: 0.0,
            window: VecDeque::new(),
            last_vision_ns: [None; 2],
            pending: None,
            last_accepted_ns: None,
            vlpo: Vlpo::new(VlpoConfig::default()),
        }
    }

    fn input(&self) -> Twist {
        let mut t = self.odometry;
        if let Some((_, w)) = self.imu_rate {
            t.omega_radps = w - self.gyro_bias;
        }
        t
    }

    /// Process noise standard deviations over `dt` seconds moving `distance_m`.
    fn process(&self, dt: f64, distance_m: f64) -> Matrix3<f64> {
        let c = &self.config;
        let steps = (dt / c.step_s).max(0.0);
        let extra = c.process_speed_fraction * distance_m;
        let sd = [
            (c.process_sd[0].powi(2) * steps + extra * extra).sqrt(),
            (c.process_sd[1].powi(2) * steps + extra * extra).sqrt(),
            c.process_sd[2] * steps.sqrt(),
        ];
        diag(sd, 1.0)
    }

    /// The IMU's newest yaw rate, rad/s.
    pub fn on_yaw_rate(&mut self, t_ns: u64, omega_radps: f64) {
        let tau = self.config.gyro_bias_tau_s;
        if tau > 0.0 && self.odometry == Twist::default() {
            if let Some((t0, _)) = self.imu_rate {
                let dt = (t_ns.saturating_sub(t0) as f64 * 1e-9).min(0.1);
                self.gyro_bias += (omega_radps - self.gyro_bias) * (dt / tau).min(1.0);
            }
        }
        self.imu_rate = Some((t_ns, omega_radps));
        self.log.push(t_ns, self.input());
    }

    /// A vision pose of the control centre at its exposure time, with the covariance vision
    /// reports (used by VLPO; the filter uses `R_n`).
    pub fn on_vision(&mut self, t_exposure_ns: u64, pose: Vector3<f64>, cov: Matrix3<f64>) {
        self.on_camera_vision(0, t_exposure_ns, pose, cov, None);
    }

    /// [`PaperFusion::on_vision`] from camera `camera` (0 front, 1 back): with reported
    /// covariances, each camera's frames are decorrelated against its own and given its own
    /// vibration ([`PaperConfig::back_vision`]), grown to where the frame was seen from
    /// (`sight`, if known).
    pub fn on_camera_vision(
        &mut self,
        camera: u8,
        t_exposure_ns: u64,
        pose: Vector3<f64>,
        cov: Matrix3<f64>,
        sight: Option<crate::node::Sight>,
    ) {
        let c = usize::from(camera.min(1));
        let cov = match self.config.vision {
            VisionNoise::Fixed(_) => cov,
            VisionNoise::Reported(front) => {
                let (correlation, extra, at_m) = match (c, self.config.back_vision) {
                    (1, Some(back)) => back,
                    _ => (
                        front,
                        self.config.vision_extra_cov,
                        self.config.vision_vibration_at_m,
                    ),
                };
                let extra = crate::node::vibration_at(&extra, at_m, sight);
                let interval = self.last_vision_ns[c]
                    .map_or(f64::INFINITY, |t| t_exposure_ns.abs_diff(t) as f64 * 1e-9);
                (cov + extra) * correlation.factor(interval)
            }
        };
        self.last_vision_ns[c] = Some(t_exposure_ns);
        self.window.push_back((t_exposure_ns, pose, cov));
        while self.window.len() > self.config.window.max(1) {
            self.window.pop_front();
        }
        let mut newest = (pose, cov);
        if self.config.use_vlpo && self.window.len() >= 2 {
            let frames: Vec<Frame> = (0..self.window.len())
                .map(|i| {
                    let (t, p, c) = self.window[i];
                    let (motion, motion_cov) = match self.window.get(i + 1) {
                        Some(next) => {
                            let motion = self.log.motion(t, next.0);
                            let dt = next.0.saturating_sub(t) as f64 * 1e-9;
                            let sd = self.process(dt.max(1e-4), motion.xy().norm());
                            (motion, sd * sd)
                        }
                        None => (Vector3::zeros(), Matrix3::identity()),
                    };
                    Frame {
                        vision: p,
                        vision_cov: c,
                        motion,
                        motion_cov,
                    }
                })
                .collect();
            if let Ok(s) = self.vlpo.solve(&frames) {
                if let Some(p) = s.poses.last() {
                    newest.0 = *p;
                }
            }
        }
        self.pending = Some((t_exposure_ns, newest.0, newest.1));
    }

    /// The odometry's body twist at `t_ns`: one filter step (predict, and update with the
    /// newest vision frame carried to `t_ns`). Returns the pose and covariance after it, or
    /// `None` before the first vision frame.
    pub fn on_odometry(&mut self, t_ns: u64, twist: Twist) -> Result<Option<PoseCov>, FilterError> {
        let previous = self.last_step_ns;
        self.last_step_ns = Some(t_ns);
        let from = previous.unwrap_or(t_ns).min(t_ns);
        // The speeds in force from `at` on are the telegram's (IMU samples logged since keep
        // their rates).
        let imu = self.imu_rate.is_some();
        let restate = |log: &mut TwistLog, at: u64| {
            log.restate_from(at, |mut t| {
                t.vx_mps = twist.vx_mps;
                t.vy_mps = twist.vy_mps;
                if !imu {
                    t.omega_radps = twist.omega_radps;
                }
                t
            });
        };
        if self.config.speeds_over_previous_cycle {
            // The telegram's speeds held over the cycle that ended now, and are the best
            // guess for what comes next.
            restate(&mut self.log, from);
            self.odometry = twist;
        }
        // The step from the previous telegram: the motion the log says happened (the paper
        // read literally: the input held since the previous telegram).
        let motion = self.log.motion(from, t_ns);
        let dt = t_ns.saturating_sub(from) as f64 * 1e-9;
        let sqrt_q = self.process(dt, motion.xy().norm());
        if let Some(f) = self.filter.as_mut() {
            if dt > 0.0 {
                f.predict::<3, 6, 12>(&sqrt_q, |x, w| compose(x, &motion) + w)?;
            }
        }
        if !self.config.speeds_over_previous_cycle {
            restate(&mut self.log, t_ns);
            self.odometry = twist;
        }
        if let Some((t_exp, pose, cov)) = self.pending.take() {
            let y = compose(&pose, &self.log.motion(t_exp, t_ns));
            let sqrt_r = match self.config.vision {
                VisionNoise::Fixed(sd) => diag(sd, 1.0),
                VisionNoise::Reported(_) => match cov.cholesky() {
                    Some(c) => c.l(),
                    None => return Ok(self.filter.as_ref().map(|f| (f.x, f.covariance()))),
                },
            };
            // The paper has no gate: every frame is used (∞ by default).
            let gate = match self.last_accepted_ns {
                Some(t) if t_ns.saturating_sub(t) <= 1_000_000_000 => self.config.gate_chi2,
                _ => f64::INFINITY,
            };
            match self.filter.as_mut() {
                None => {
                    self.filter = Some(SrCdkf::new(y, sqrt_r, [false, false, true]));
                    self.last_accepted_ns = Some(t_ns);
                }
                Some(f) => {
                    let inn = f.update::<3, 3, 6, 12>(
                        &y,
                        &[false, false, true],
                        &sqrt_r,
                        gate,
                        |x, n| x + n,
                    )?;
                    if inn.applied {
                        self.last_accepted_ns = Some(t_ns);
                    }
                }
            }
        }
        Ok(self.filter.as_ref().map(|f| (f.x, f.covariance())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_late_frame_is_carried_to_the_present_by_the_odometry() {
        // The AGV drives at 0.5 m/s along +x; a vision frame exposed 0.2 s before the step
        // must land 0.1 m ahead of where it was exposed.
        let mut p = PaperFusion::new(PaperConfig {
            use_vlpo: false,
            speeds_over_previous_cycle: false,
            ..PaperConfig::default()
        });
        let v = Twist {
            vx_mps: 0.5,
            ..Twist::default()
        };
        let cov = Matrix3::identity() * 1e-6;
        assert!(p.on_odometry(0, v).unwrap().is_none());
        assert!(p.on_odometry(100_000_000, v).unwrap().is_none());
        p.on_vision(100_000_000, Vector3::new(0.05, 0.0, 0.0), cov);
        let (x, _) = p.on_odometry(300_000_000, v).unwrap().unwrap();
        assert!((x - Vector3::new(0.15, 0.0, 0.0)).norm() < 1e-9, "{x}");
        // Without new vision it predicts on: 0.1 s later, 5 cm further.
        // (Less a hair: the heading's uncertainty shortens the mean step by its cosine.)
        let (x, _) = p.on_odometry(400_000_000, v).unwrap().unwrap();
        assert!((x[0] - 0.2).abs() < 1e-6, "{x}");
    }
}
