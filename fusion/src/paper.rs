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
use crate::sr_cdkf::{FilterError, SrCdkf};
use crate::twist_log::{compose, TwistLog};
use crate::vlpo::{Frame, Vlpo, VlpoConfig};
use nalgebra::{Matrix3, Vector3};
use std::collections::VecDeque;

/// A pose `[x, y, θ]` and its covariance.
pub type PoseCov = (Vector3<f64>, Matrix3<f64>);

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
    /// Measurement noise `R_n`, standard deviations (m, m, rad).
    pub vision_sd: [f64; 3],
}

impl Default for PaperConfig {
    fn default() -> Self {
        Self {
            use_vlpo: true,
            window: 10,
            step_s: 0.1,
            process_sd: [0.002, 0.002, 0.002],
            vision_sd: [0.002, 0.002, 0.002],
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
    imu_rate: Option<f64>,
    window: VecDeque<(u64, Vector3<f64>, Matrix3<f64>)>,
    pending: Option<(u64, Vector3<f64>)>,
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
            window: VecDeque::new(),
            pending: None,
            vlpo: Vlpo::new(VlpoConfig::default()),
        }
    }

    fn input(&self) -> Twist {
        let mut t = self.odometry;
        if let Some(w) = self.imu_rate {
            t.omega_radps = w;
        }
        t
    }

    /// The IMU's newest yaw rate, rad/s.
    pub fn on_yaw_rate(&mut self, t_ns: u64, omega_radps: f64) {
        self.imu_rate = Some(omega_radps);
        self.log.push(t_ns, self.input());
    }

    /// A vision pose of the control centre at its exposure time, with the covariance vision
    /// reports (used by VLPO; the filter uses `R_n`).
    pub fn on_vision(&mut self, t_exposure_ns: u64, pose: Vector3<f64>, cov: Matrix3<f64>) {
        self.window.push_back((t_exposure_ns, pose, cov));
        while self.window.len() > self.config.window.max(1) {
            self.window.pop_front();
        }
        let mut newest = pose;
        if self.config.use_vlpo && self.window.len() >= 2 {
            let frames: Vec<Frame> = (0..self.window.len())
                .map(|i| {
                    let (t, p, c) = self.window[i];
                    let (motion, motion_cov) = match self.window.get(i + 1) {
                        Some(next) => {
                            let steps = (next.0.saturating_sub(t) as f64 * 1e-9
                                / self.config.step_s)
                                .max(1e-3);
                            (
                                self.log.motion(t, next.0),
                                diag(self.config.process_sd.map(|v| v * v), steps),
                            )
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
                    newest = *p;
                }
            }
        }
        self.pending = Some((t_exposure_ns, newest));
    }

    /// The odometry's body twist at `t_ns`: one filter step (predict, and update with the
    /// newest vision frame carried to `t_ns`). Returns the pose and covariance after it, or
    /// `None` before the first vision frame.
    pub fn on_odometry(&mut self, t_ns: u64, twist: Twist) -> Result<Option<PoseCov>, FilterError> {
        let input = self.input();
        let dt = self
            .last_step_ns
            .map_or(0.0, |t0| t_ns.saturating_sub(t0) as f64 * 1e-9);
        self.last_step_ns = Some(t_ns);
        if let Some(f) = self.filter.as_mut() {
            if dt > 0.0 {
                let sqrt_q = diag(self.config.process_sd, (dt / self.config.step_s).sqrt());
                f.predict::<3, 6, 12>(&sqrt_q, |x, w| crate::motion::propagate(x, &input, dt, w))?;
            }
        }
        self.odometry = twist;
        self.log.push(t_ns, self.input());
        if let Some((t_exp, pose)) = self.pending.take() {
            let y = compose(&pose, &self.log.motion(t_exp, t_ns));
            let sqrt_r = diag(self.config.vision_sd, 1.0);
            match self.filter.as_mut() {
                None => self.filter = Some(SrCdkf::new(y, sqrt_r, [false, false, true])),
                Some(f) => {
                    // The paper has no gate: every frame is used.
                    f.update::<3, 3, 6, 12>(
                        &y,
                        &[false, false, true],
                        &sqrt_r,
                        f64::INFINITY,
                        |x, n| x + n,
                    )?;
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
