//! The simulated hall's sensors: what the camera (through vision), the PLC's odometry, the IMU
//! and the platform report while the AGV follows a [`Trajectory`]. Every noise and error model
//! is stated here with where its values come from; `docs/accuracy.md` has the table. None of
//! them is chosen for how an estimator does on it.
//!
//! Vision is modelled (the fast default): each camera frame gives the pose of the camera's
//! rotation centre `[x, y, θ]` with the error the paper measured. The error has four parts:
//!
//! - **Size and shape** (paper Fig. 10–11, Eq. 10–11): an ellipse with its major axis along the
//!   line of sight (depth is what PnP sees worst). Its semi-axes grow with the distance d and the
//!   view angle α as Eq. 11 fits them, normalised so that the major semi-axis is the 2 mm the
//!   paper measured at 6 m head-on (Fig. 10). Eq. 11 is a fit and falls to zero near 4.2 m; below
//!   that the semi-axes follow PnP's physics instead, depth ∝ d² and lateral ∝ d, through the same
//!   6 m values. Yaw: 0.02° at 6 m (Fig. 10), ∝ d.
//! - **Vibration, correlated in time**: the paper traces the jitter of Fig. 10 to the AGV's
//!   vibration. Half the variance is white (blob-centre noise), half a first-order Gauss–Markov
//!   process with a 0.1 s correlation time (structural vibration around 1.6 Hz and below; an
//!   assumption, the paper gives no spectrum).
//! - **The hardware as built** ([`Hardware`]), fixed per seed: the camera's focal length and
//!   principal point differ from its lab calibration by 0.02 % and 0.3 px (σ, a careful OpenCV
//!   calibration), which bias the pose along and across the line of sight in proportion to d;
//!   the rotation centre sits 5 mm (σ per axis) from where the drawings put it, and the
//!   platform's zero is 0.1° (σ) off the AGV's axis. What the system believes of these
//!   ([`Belief`]) comes from the calibration procedure (`crate::calibration`), which this
//!   simulator also runs.
//! - **The platform angle**, read to 0.01° (its step): the quantisation error enters the yaw.
//!
//! Vision sees the target at 3.5–10 m and within ±45° of its normal, except during occlusions.

use crate::world::{Trajectory, TruthSample};
use agvloc_fusion::kinematics::{Geometry, Twist};
use agvloc_fusion::mounting::Mounting;
use agvloc_fusion::vision_node::VisionCore;
use nalgebra::{Matrix2, Matrix3, Rotation2, Vector2, Vector3};
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal, StandardUniform};

/// The sensors' error models. `Default` is the documented model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorModel {
    /// Camera frame rate, Hz (the paper's camera; it could process 5 Hz of it).
    pub camera_hz: f64,
    /// Vision's major (depth) semi-axis at 6 m head-on, m (paper Fig. 10: 2 mm).
    pub vision_major_6m_m: f64,
    /// Vision's yaw standard deviation at 6 m, rad (paper Fig. 10: 0.02°).
    pub vision_yaw_6m_rad: f64,
    /// Fraction of the vision variance that is white; the rest is vibration.
    pub vision_white_fraction: f64,
    /// Correlation time of the vibration, s.
    pub vibration_tau_s: f64,
    /// Focal length calibration residual, relative σ.
    pub focal_rel_sd: f64,
    /// Principal point calibration residual σ, px; and the focal length in px to scale it.
    pub principal_point_sd_px: f64,
    /// The camera's focal length, px (docs/design.md §5's camera.toml).
    pub focal_px: f64,
    /// The rotation centre's place on the AGV, as built against the drawings, σ per axis, m.
    pub mounting_sd_m: f64,
    /// The platform's zero against the AGV's axis, as mounted, σ, rad.
    pub platform_zero_sd_rad: f64,
    /// The platform's angle step, rad (0.01°).
    pub platform_step_rad: f64,
    /// Valid camera–target distances, m.
    pub range_m: (f64, f64),
    /// Largest view angle off the target's normal, rad.
    pub max_view_rad: f64,
    /// Odometry rate, Hz (the PLC telegram, paper: 10 Hz).
    pub odometry_hz: f64,
    /// Wheel speed noise σ: a floor (m/s) plus a fraction of the speed. Still wheels read 0.
    pub wheel_speed_sd: (f64, f64),
    /// Per-wheel speed scale error σ (tyre wear and load), relative, fixed per seed.
    pub wheel_scale_sd: f64,
    /// Steering angle noise σ per sample, and per-wheel fixed offset σ, rad.
    pub steer_sd_rad: (f64, f64),
    /// Slip: mean driving time between slips, s; their duration, s; the slipping wheel's speed
    /// excess, relative.
    pub slip: (f64, f64, f64),
    /// IMU rate, Hz (paper: 60 Hz).
    pub imu_hz: f64,
    /// Gyro noise density, rad/s/√Hz (Xsens MTi-630 datasheet: 0.007 °/s/√Hz), and the
    /// bandwidth it is sampled over, Hz.
    pub gyro_noise: (f64, f64),
    /// Gyro turn-on bias σ, rad/s, fixed per seed.
    pub gyro_bias_sd_radps: f64,
    /// Gyro in-run bias instability σ, rad/s (MTi-630: 8 °/h), and its correlation time, s.
    pub gyro_bias_walk: (f64, f64),
    /// Platform angle report rate, Hz (paper: 10 Hz).
    pub platform_hz: f64,
    /// How vision is simulated.
    pub vision: VisionMode,
    /// The tyres' common scale error, fixed per run, drawn uniformly within ± this (tyre wear,
    /// load and pressure; about ±3 %): every wheel reports `1 + e` times its true speed.
    pub tyre_scale_range: f64,
    /// The hall's harder error sources (all off by default; `paper-hard` turns them on).
    pub hard: HardErrors,
}

/// Error sources of a real hall beyond the paper's, each switchable (zero: off). The values of
/// [`HardErrors::on`] are assumptions, each with its reasoning in `docs/accuracy.md`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct HardErrors {
    /// Vision outliers: the fraction of frames whose pose is wrong (a wrong LED
    /// correspondence, a reflection merged into a blob), the range of their position error
    /// (m, uniform, in a random direction) and their largest yaw error (rad, uniform ±).
    pub outliers: (f64, (f64, f64), f64),
    /// The platform angle's time against the exposure: a fixed offset and a jitter σ, s (the
    /// angle used for a frame was read that much later than the exposure).
    pub platform_timing_s: (f64, f64),
    /// The camera's exposure timestamp against the true mid-exposure: jitter σ, s.
    pub exposure_jitter_s: f64,
    /// The PLC telegram's timestamp on the PC against its true sampling time: a fixed offset
    /// (s), a drift (relative: 50e-6 is 50 ppm) and a reception jitter σ (s).
    pub plc_stamp: (f64, f64, f64),
}

impl HardErrors {
    /// All of them on, at the documented sizes.
    pub fn on() -> Self {
        Self {
            outliers: (0.01, (0.02, 0.20), 1f64.to_radians()),
            platform_timing_s: (0.002, 0.002),
            exposure_jitter_s: 0.0005,
            plc_stamp: (0.005, 50e-6, 0.002),
        }
    }
}

impl Default for SensorModel {
    fn default() -> Self {
        let deg = std::f64::consts::PI / 180.0;
        Self {
            camera_hz: 25.0,
            vision_major_6m_m: 0.002,
            vision_yaw_6m_rad: 0.02 * deg,
            vision_white_fraction: 0.5,
            vibration_tau_s: 0.1,
            focal_rel_sd: 2e-4,
            principal_point_sd_px: 0.3,
            focal_px: 3826.0,
            // Assumptions: a bracket welded to drawing tolerance (±10 mm), a platform bolted
            // on by eye along the AGV's axis (±0.2°). The calibration measures both.
            mounting_sd_m: 0.005,
            platform_zero_sd_rad: 0.1 * deg,
            platform_step_rad: 0.01 * deg,
            range_m: (3.5, 10.0),
            max_view_rad: 45.0 * deg,
            odometry_hz: 10.0,
            // Assumptions (the paper gives no odometry figures): 3 mm/s + 0.5 % speed noise
            // (encoder counts per 0.1 s), 0.2 % scale per wheel, steering 0.05° noise and
            // 0.05° offset (14-bit absolute encoders), a 0.3 s, 3 % slip every 30 s of driving.
            wheel_speed_sd: (0.003, 0.005),
            wheel_scale_sd: 0.002,
            steer_sd_rad: (0.05 * deg, 0.05 * deg),
            slip: (30.0, 0.3, 0.03),
            imu_hz: 60.0,
            gyro_noise: (0.007 * deg, 30.0),
            // Assumption: 0.05 °/s left after the IMU's own start-up.
            gyro_bias_sd_radps: 0.05 * deg,
            gyro_bias_walk: (8.0 / 3600.0 * deg, 100.0),
            platform_hz: 10.0,
            vision: VisionMode::Model,
            tyre_scale_range: 0.03,
            hard: HardErrors::default(),
        }
    }
}

/// How vision is simulated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VisionMode {
    /// The error model above (fast).
    Model,
    /// Frames rendered at the (vibrating) camera's pose through the real vision library.
    Render,
}

/// The AGV's sensors as built: how they differ from their nominal values, fixed for one AGV
/// (one seed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hardware {
    /// The real focal length over the lab-calibrated one, minus 1.
    pub focal_err: f64,
    /// The real principal point's offset from the lab-calibrated one, over the focal length
    /// (rad, horizontal).
    pub pp_err: f64,
    /// Where the rotation centre really is on the AGV.
    pub mounting: Mounting,
    /// The platform's zero: it reads its true angle from the AGV's axis minus this, rad.
    pub platform_zero_rad: f64,
    /// Per-wheel speed scale errors (FL FR RL RR), relative.
    pub wheel_scales: [f64; 4],
    /// Per-wheel steering offsets, rad.
    pub steer_offsets_rad: [f64; 4],
    /// The gyro's turn-on bias, rad/s.
    pub gyro_bias_radps: f64,
    /// The tyres' common scale error: every wheel reports `1 + tyre_scale` times its speed.
    pub tyre_scale: f64,
}

impl Hardware {
    /// The lens as built: `nominal` (the lab calibration) off by this AGV's focal and
    /// principal-point residuals.
    pub fn lens_as_built(
        &self,
        nominal: &agvloc_fusion::camera::Camera,
    ) -> agvloc_fusion::camera::Camera {
        agvloc_fusion::camera::Camera {
            fx: nominal.fx * (1.0 + self.focal_err),
            fy: nominal.fy * (1.0 + self.focal_err),
            cx: nominal.cx + self.pp_err * nominal.fx,
            ..*nominal
        }
    }

    /// Draws the hardware of `model` for an AGV whose rotation centre the drawings put at
    /// `drawn`.
    pub fn draw(model: &SensorModel, drawn: &Mounting, rng: &mut ChaCha8Rng) -> Self {
        let focal_err = model.focal_rel_sd * normal(rng);
        let pp_err = model.principal_point_sd_px * normal(rng) / model.focal_px;
        let mounting = Mounting {
            rotation_centre_body_m: drawn.rotation_centre_body_m
                + Vector2::new(normal(rng), normal(rng)) * model.mounting_sd_m,
        };
        let wheel_scales = std::array::from_fn(|_| model.wheel_scale_sd * normal(rng));
        let steer_offsets_rad = std::array::from_fn(|_| model.steer_sd_rad.1 * normal(rng));
        let gyro_bias_radps = model.gyro_bias_sd_radps * normal(rng);
        let platform_zero_rad = model.platform_zero_sd_rad * normal(rng);
        let tyre_scale = model.tyre_scale_range * (2.0 * uniform(rng) - 1.0);
        Self {
            tyre_scale,
            focal_err,
            pp_err,
            mounting,
            platform_zero_rad,
            wheel_scales,
            steer_offsets_rad,
            gyro_bias_radps,
        }
    }
}

impl Hardware {
    /// Modelled vision's bias from the lens as built, with the rotation centre at `los` from
    /// the target's centre (world, m): the focal length's error along the line of sight and
    /// the principal point's across it, both ∝ distance; and the yaw's (rad; the platform's
    /// zero enters through the platform's reading).
    pub fn vision_bias(&self, los: &Vector2<f64>) -> (Vector2<f64>, f64) {
        let perp = Vector2::new(-los[1], los[0]);
        (los * self.focal_err + perp * self.pp_err, self.pp_err)
    }
}

/// What the system believes of its hardware: the calibration it runs with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Belief {
    /// The rotation centre's place on the AGV.
    pub mounting: Mounting,
    /// The vision calibration (yaw offset and correction; the rotation centre in the camera is
    /// the camera centre in this simulator).
    pub vision: agvloc_fusion::vision::Calibration,
}

impl Belief {
    /// The uncalibrated system: the drawings' mounting, no corrections.
    pub fn nominal(drawn: &Mounting) -> Self {
        Self {
            mounting: *drawn,
            vision: agvloc_fusion::vision::Calibration::default(),
        }
    }
}

/// Vision through rendered frames: the LED renderer at the camera's real pose (with the real
/// lens), then the vision node's logic ([`VisionCore`]) with the lab calibration and what the
/// system believes, tracking from the last pose.
struct RenderedVision {
    actual: agvloc_fusion::camera::Camera,
    target: agvloc_fusion::target::Target,
    core: VisionCore,
}

impl RenderedVision {
    fn new(
        nominal: agvloc_fusion::camera::Camera,
        actual: agvloc_fusion::camera::Camera,
        target: &Target,
        calibration: agvloc_fusion::vision::Calibration,
        platform_step_rad: f64,
    ) -> Self {
        let led_target = led_target(target);
        let mut core = VisionCore::new(
            nominal,
            led_target.clone(),
            calibration,
            agvloc_fusion::vision::VisionConfig::default(),
            platform_step_rad,
        );
        // The simulated calibration measured about the hall's target centre.
        core.target_centres_m = vec![target.centre_m];
        Self {
            actual,
            target: led_target,
            core,
        }
    }

    /// One frame, exposed at `t_ns`, from a camera at `centre` looking along `yaw` with the
    /// platform reading `platform`: the rotation centre's pose (AGV yaw) and its covariance, or
    /// `None` if vision finds no pose.
    fn frame(
        &mut self,
        t_ns: u64,
        noise_seed: u64,
        centre: nalgebra::Vector3<f64>,
        yaw: f64,
        platform: f64,
    ) -> Option<(Vector3<f64>, Matrix3<f64>)> {
        use agvloc_fusion::blobs::Image;
        let pose = agvloc_fusion::pnp::Pose::looking(centre, yaw, 0.0, 0.0);
        let config = crate::render::RenderConfig {
            seed: noise_seed,
            jitter_px: 0.0,
            noise_everywhere: false,
            ..crate::render::RenderConfig::default()
        };
        let f = crate::render::render(&self.actual, &self.target, &pose, &config);
        let img = Image::new(f.width, f.height, &f.pixels).ok()?;
        self.core.platform(t_ns, platform);
        let out = self.core.frame(t_ns, &img);
        out.into_iter()
            .find(|o| o.t_ns == t_ns)
            .and_then(|o| o.fix.ok())
            .map(|fix| (fix.pose, fix.cov))
    }
}

/// A frame of the run `rec` at `t_ns` (its event time), as the camera saw it: the LED target
/// (`target` placed by [`led_target`]) rendered from the rotation centre of the AGV as built,
/// looking level at the target's centre (the platform tracking it), through the real lens
/// (the nominal one of `focal_px` off by the hardware's residuals). No vibration and no jitter:
/// a picture for a person (`sim --realtime --frames-hz`), not a measurement.
pub fn camera_frame(
    rec: &Recording,
    target: &Target,
    focal_px: f64,
    t_ns: u64,
    seed: u64,
) -> crate::render::Frame {
    let pose = rec.truth_at(t_ns);
    let rc = rec.hardware.mounting.to_rotation_centre(&pose);
    let los = Vector2::new(rc[0], rc[1]) - target.centre_m;
    let yaw = los[1].atan2(los[0]) + std::f64::consts::PI;
    let camera =
        agvloc_fusion::pnp::Pose::looking(nalgebra::Vector3::new(rc[0], rc[1], 0.0), yaw, 0.0, 0.0);
    let nominal = agvloc_fusion::camera::Camera {
        fx: focal_px,
        fy: focal_px,
        ..agvloc_fusion::camera::Camera::default()
    };
    let actual = rec.hardware.lens_as_built(&nominal);
    let config = crate::render::RenderConfig {
        seed,
        jitter_px: 0.0,
        noise_everywhere: false,
        ..crate::render::RenderConfig::default()
    };
    crate::render::render(&actual, &led_target(target), &camera, &config)
}

/// The reference LED target turned to face along `target`'s normal, at its centre: the LEDs
/// the simulated hall's camera sees.
pub fn led_target(target: &Target) -> agvloc_fusion::target::Target {
    use agvloc_fusion::target::{Led, Target as LedTarget};
    let base = LedTarget::default();
    let turn =
        nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), target.normal_rad);
    let leds = base
        .leds
        .iter()
        .map(|l| Led {
            id: l.id,
            position_m: turn * l.position_m
                + nalgebra::Vector3::new(target.centre_m[0], target.centre_m[1], 0.0),
        })
        .collect();
    LedTarget::new(base.name.clone(), leds).unwrap_or(base)
}

/// What a sensor reported.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reading {
    /// A camera frame through vision: the rotation centre's pose and the covariance vision
    /// reports for it (the stationary noise, not the unknown calibration residuals).
    Vision {
        /// Frame number (25 Hz, counting frames the target was visible in or not).
        frame: u64,
        /// The camera (0 front, 1 back).
        camera: u8,
        /// The target it saw (1 with a single target).
        target: u16,
        /// The rotation centre `[x, y, θ]`, θ the AGV's yaw.
        pose: Vector3<f64>,
        /// Its covariance.
        cov: Matrix3<f64>,
    },
    /// The PLC's wheels, FL FR RL RR.
    Wheels {
        /// Steering angles, rad.
        steer_rad: [f64; 4],
        /// Wheel speeds, m/s.
        speed_mps: [f64; 4],
    },
    /// The IMU's yaw rate, rad/s.
    YawRate(f64),
    /// The platform's angle, rad (quantised to its step).
    Platform(f64),
}

/// A reading at the time of its physical event (exposure, sample), ns from the start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Event {
    /// Event time, ns.
    pub t_ns: u64,
    /// The reading.
    pub reading: Reading,
}

/// A simulated run: ground truth at 1 ms and every sensor event in time order.
#[derive(Debug, Clone)]
pub struct Recording {
    /// Truth every millisecond from 0.
    pub truth: Vec<TruthSample>,
    /// The events, in event-time order.
    pub events: Vec<Event>,
    /// The rotation centre's place the system believes (its calibration): the front (or
    /// only) camera's.
    pub mounting: Mounting,
    /// … and the back camera's, if there is one.
    pub back_mounting: Option<Mounting>,
    /// The platforms' hand-overs from target to target (a hall of several targets).
    pub handovers: Vec<Handover>,
    /// The hardware as it really is.
    pub hardware: Hardware,
    /// The wheel geometry.
    pub geometry: Geometry,
    /// The targets where the system believes they stand (their placement from
    /// `calibrate target`), by id: what a deployed fusion node knows of them.
    pub placements: Vec<agvloc_fusion::handover::Placement>,
}

impl Recording {
    /// Where the system believes camera `camera`'s rotation centre is (none: no such camera).
    pub fn mounting_of(&self, camera: u8) -> Option<Mounting> {
        match camera {
            0 => Some(self.mounting),
            1 => self.back_mounting,
            _ => None,
        }
    }

    /// The truth at `t_ns`, interpolated between the millisecond samples.
    pub fn truth_at(&self, t_ns: u64) -> Vector3<f64> {
        let k = (t_ns / 1_000_000) as usize;
        let Some(a) = self.truth.get(k) else {
            return self.truth.last().map_or(Vector3::zeros(), |s| s.pose);
        };
        let Some(b) = self.truth.get(k + 1) else {
            return a.pose;
        };
        let f = (t_ns % 1_000_000) as f64 * 1e-6;
        let d = b.pose - a.pose;
        let dth = agvloc_fusion::sr_cdkf::wrap(d[2]);
        Vector3::new(
            a.pose[0] + f * d[0],
            a.pose[1] + f * d[1],
            agvloc_fusion::sr_cdkf::wrap(a.pose[2] + f * dth),
        )
    }
}

/// A first-order Gauss–Markov process of unit variance.
#[derive(Debug, Clone, Copy)]
pub(crate) struct GaussMarkov {
    value: f64,
    tau_s: f64,
}

impl GaussMarkov {
    pub(crate) fn new(rng: &mut ChaCha8Rng, tau_s: f64) -> Self {
        Self {
            value: normal(rng),
            tau_s,
        }
    }
    pub(crate) fn step(&mut self, rng: &mut ChaCha8Rng, dt_s: f64) -> f64 {
        let phi = (-dt_s / self.tau_s.max(1e-9)).exp();
        self.value = phi * self.value + (1.0 - phi * phi).sqrt() * normal(rng);
        self.value
    }
}

/// The turn a head makes, signed (rad), from pointing `from` to pointing `to` (angles from the
/// AGV's axis) when its reading (the angle less its `zero`) never crosses 0°/360°: as the
/// daemon's platform node turns it (docs/targets.md, "Hand-over"), the long way round where
/// the short one would cross.
fn head_turn(from: f64, to: f64, zero: f64) -> f64 {
    let reading = |a: f64| (a - zero).rem_euclid(std::f64::consts::TAU);
    reading(to) - reading(from)
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

fn uniform(rng: &mut ChaCha8Rng) -> f64 {
    StandardUniform.sample(rng)
}

pub use agvloc_fusion::vision::eq11;

impl SensorModel {
    /// Vision's standard deviations at distance `d_m` and view angle `alpha`: major (along the
    /// line of sight) and minor semi-axes, m, and yaw, rad.
    pub fn vision_sd(&self, d_m: f64, alpha: f64) -> (f64, f64, f64) {
        let (qx6, qy6) = eq11(6.0, 0.0);
        let minor_6m = self.vision_major_6m_m * (qy6 / qx6).sqrt();
        let (major, minor, yaw) = agvloc_fusion::vision::eq11_growth(d_m, alpha);
        (
            self.vision_major_6m_m * major,
            minor_6m * minor,
            self.vision_yaw_6m_rad * yaw,
        )
    }
}

/// Where the target is and which way it faces.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Target {
    /// Its centre, world, m.
    pub centre_m: Vector2<f64>,
    /// The direction of its normal (towards the hall), rad.
    pub normal_rad: f64,
}

/// Simulates `trajectory` (with the target as given, occluded during `occlusions`, seconds)
/// for `duration_s` seconds with the sensors of `model`, seeded: the hardware drawn from the
/// seed, the system uncalibrated (it believes the drawings).
pub fn simulate(
    trajectory: &Trajectory,
    target: &Target,
    occlusions: &[(f64, f64)],
    duration_s: f64,
    model: &SensorModel,
    seed: u64,
) -> Recording {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let drawn = Mounting::forward(trajectory.camera_forward_m);
    let hardware = Hardware::draw(model, &drawn, &mut rng);
    simulate_with(
        trajectory,
        target,
        occlusions,
        duration_s,
        model,
        &hardware,
        &Belief::nominal(&drawn),
        &mut rng,
    )
}

/// [`simulate`] for given hardware and what the system believes of it, with the noise drawn
/// from `rng`.
#[allow(clippy::too_many_arguments)]
pub fn simulate_with(
    trajectory: &Trajectory,
    target: &Target,
    occlusions: &[(f64, f64)],
    duration_s: f64,
    model: &SensorModel,
    hardware: &Hardware,
    belief: &Belief,
    rng: &mut ChaCha8Rng,
) -> Recording {
    let chain = Chain {
        camera: 0,
        hardware,
        belief,
        occlusions,
        offset_s: 0.0,
    };
    simulate_chains(
        trajectory,
        &Aim::Fixed(target),
        (&chain, None),
        duration_s,
        model,
        rng,
    )
}

/// A target of a hall: where it really stands and where its calibration (`calibrate target`)
/// put it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HallTarget {
    /// Its id.
    pub id: u16,
    /// Where it really is.
    pub placed: Target,
    /// Where the system believes it is.
    pub believed: Target,
}

impl HallTarget {
    /// The target as the hand-over sees it: where the system believes it is.
    pub fn placement(&self) -> agvloc_fusion::handover::Placement {
        agvloc_fusion::handover::Placement {
            id: self.id,
            centre_m: self.believed.centre_m,
            normal_rad: self.believed.normal_rad,
        }
    }
}

/// What the cameras look at.
#[derive(Debug, Clone, Copy)]
pub enum Aim<'a> {
    /// One target, always in the platform's sight (the paper's set-up): id 1, placed exactly
    /// where it is believed to be.
    Fixed(&'a Target),
    /// Several targets: each camera's platform chooses one by the hand-over rule
    /// ([`agvloc_fusion::handover::choose`]) from the AGV's pose and motion, and turns to a new
    /// one at `slew_radps`, seeing nothing while it turns. Modelled vision only.
    Hall {
        /// The hall's targets.
        targets: &'a [HallTarget],
        /// The rule's settings.
        handover: agvloc_fusion::handover::HandoverConfig,
        /// The platform's turning speed, rad/s.
        slew_radps: f64,
        /// How often the platform decides, s.
        decide_every_s: f64,
    },
}

/// One camera on its platform: the hardware as built (its lens, where its rotation centre
/// really is, its platform's zero; the wheel and gyro fields of `hardware` are used for camera
/// 0 only), what the system believes of it, its outages (s) and its frames' offset from camera
/// 0's clock, s.
#[derive(Debug, Clone, Copy)]
pub struct Chain<'a> {
    /// Its id on `vision/pose` (0 front, 1 back).
    pub camera: u8,
    /// The hardware as built.
    pub hardware: &'a Hardware,
    /// What the system believes of it.
    pub belief: &'a Belief,
    /// When it sees nothing, s.
    pub occlusions: &'a [(f64, f64)],
    /// Its first frame's time, s (two cameras are not synchronised).
    pub offset_s: f64,
}

/// A camera's platform turned from one target to another.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Handover {
    /// The camera.
    pub camera: u8,
    /// When it decided, s.
    pub t_s: f64,
    /// The target it looked at (none: nothing in view before).
    pub from: Option<u16>,
    /// The one it turns to (none: nothing in view any more).
    pub to: Option<u16>,
    /// How long the turn takes, s (no frames meanwhile).
    pub turn_s: f64,
}

/// Simulates `trajectory` for `duration_s` seconds with the sensors of `model`: the front
/// camera (`chains.0`) looking at what `aim` says, the odometry, IMU and platform of its
/// hardware, then the back camera if there is one (`chains.1`), with the noise drawn from `rng`
/// in that order.
pub fn simulate_chains(
    trajectory: &Trajectory,
    aim: &Aim,
    chains: (&Chain, Option<&Chain>),
    duration_s: f64,
    model: &SensorModel,
    rng: &mut ChaCha8Rng,
) -> Recording {
    let geometry = Geometry::rectangle(4.0, 1.6).unwrap_or_else(|_| unreachable!());
    let (front, back) = chains;
    let hw = *front.hardware;
    let actual = hw.mounting;
    let (scales, offsets, bias0) = (hw.wheel_scales, hw.steer_offsets_rad, hw.gyro_bias_radps);

    let mut tr = trajectory.clone();
    if duration_s > tr.duration_s() {
        tr.segments.push(crate::world::Segment {
            t0_s: tr.duration_s(),
            t1_s: duration_s,
            twist: Twist::default(),
        });
    }
    let truth: Vec<TruthSample> = tr
        .sample(1e-3)
        .into_iter()
        .take_while(|s| s.t_s <= duration_s + 1e-9)
        .collect();
    let mut rec = Recording {
        truth,
        events: Vec::new(),
        mounting: front.belief.mounting,
        back_mounting: back.map(|c| c.belief.mounting),
        hardware: hw,
        geometry,
        handovers: Vec::new(),
        placements: match aim {
            Aim::Fixed(t) => vec![agvloc_fusion::handover::Placement {
                id: 1,
                centre_m: t.centre_m,
                normal_rad: t.normal_rad,
            }],
            Aim::Hall { targets, .. } => targets.iter().map(HallTarget::placement).collect(),
        },
    };
    let n = |hz: f64| (duration_s * hz).floor() as u64;
    camera(&mut rec, &tr, aim, front, &[], duration_s, model, rng);
    let twist_at = |t_s: f64| tr.twist_at(t_s);
    let target = match aim {
        Aim::Fixed(t) => **t,
        Aim::Hall { targets, .. } => targets.first().map_or(
            Target {
                centre_m: Vector2::zeros(),
                normal_rad: 0.0,
            },
            |t| t.placed,
        ),
    };

    // Odometry, offset from the camera's clock by 13 ms.
    let mut slip_until = -1.0f64;
    let mut slip_wheel = 0usize;
    let odo_dt = 1.0 / model.odometry_hz;
    for k in 0..=n(model.odometry_hz) {
        let t_s = k as f64 * odo_dt + 0.013;
        if t_s > duration_s {
            break;
        }
        // Steering is read at the telegram's time; a wheel's speed is its encoder count over
        // the telegram's interval (the mean speed over the last 0.1 s).
        let twist = twist_at(t_s);
        let mut cmds = geometry.wheel_commands(twist);
        let steps = 20;
        let mut mean = [0.0; 4];
        let mut moving = false;
        for j in 0..steps {
            let tw = twist_at(t_s - odo_dt * (j as f64 + 0.5) / steps as f64);
            moving |= tw != Twist::default();
            // What each wheel rolled along its (present) heading.
            for (i, w) in geometry.wheels.iter().enumerate() {
                let vx = tw.vx_mps - tw.omega_radps * w.y_m;
                let vy = tw.vy_mps + tw.omega_radps * w.x_m;
                let (sd, cd) = cmds[i].0.sin_cos();
                mean[i] += (vx * cd + vy * sd) / steps as f64;
            }
        }
        for (c, m) in cmds.iter_mut().zip(mean) {
            c.1 = m;
        }
        if moving && t_s >= slip_until && uniform(rng) < odo_dt / model.slip.0 {
            slip_until = t_s + model.slip.1;
            slip_wheel = (uniform(rng) * 4.0) as usize % 4;
        }
        let mut steer = [0.0; 4];
        let mut speed = [0.0; 4];
        for i in 0..4 {
            let (a, s) = cmds[i];
            steer[i] = a + offsets[i] + model.steer_sd_rad.0 * normal(rng);
            if moving {
                let sd = model.wheel_speed_sd.0 + model.wheel_speed_sd.1 * s.abs();
                let slip = if t_s < slip_until && i == slip_wheel {
                    1.0 + model.slip.2
                } else {
                    1.0
                };
                speed[i] = s * (1.0 + scales[i]) * (1.0 + hw.tyre_scale) * slip + sd * normal(rng);
            }
        }
        // What the PC believes the telegram's time is.
        let (offset, drift, jitter_sd) = model.hard.plc_stamp;
        let jitter = if jitter_sd > 0.0 {
            jitter_sd * normal(rng)
        } else {
            0.0
        };
        let stamp_s = (t_s + offset + drift * t_s + jitter).max(0.0);
        rec.events.push(Event {
            t_ns: (stamp_s * 1e9).round() as u64,
            reading: Reading::Wheels {
                steer_rad: steer,
                speed_mps: speed,
            },
        });
    }

    // IMU, offset by 5 ms.
    let imu_dt = 1.0 / model.imu_hz;
    let sd = model.gyro_noise.0 * model.gyro_noise.1.sqrt();
    let mut walk = GaussMarkov::new(rng, model.gyro_bias_walk.1);
    for k in 0..=n(model.imu_hz) {
        let t_s = k as f64 * imu_dt + 0.005;
        if t_s > duration_s {
            break;
        }
        let bias = bias0 + model.gyro_bias_walk.0 * walk.step(rng, imu_dt);
        let w = twist_at(t_s).omega_radps + bias + sd * normal(rng);
        rec.events.push(Event {
            t_ns: (t_s * 1e9).round() as u64,
            reading: Reading::YawRate(w),
        });
    }

    // Platform.
    let pf_dt = 1.0 / model.platform_hz;
    for k in 0..=n(model.platform_hz) {
        let t_ns = (k as f64 * pf_dt * 1e9).round() as u64;
        // The front platform points at the target it chose last (in a hall).
        let target = match aim {
            Aim::Fixed(_) => target,
            Aim::Hall { targets, .. } => {
                let t_s = t_ns as f64 * 1e-9;
                let chosen = rec
                    .handovers
                    .iter()
                    .rfind(|h| h.camera == front.camera && h.t_s <= t_s)
                    .and_then(|h| h.to)
                    .and_then(|id| targets.iter().find(|t| t.id == id));
                match chosen {
                    Some(t) => t.placed,
                    None => continue,
                }
            }
        };
        let pose = rec.truth_at(t_ns);
        let rc = actual.to_rotation_centre(&pose);
        let bearing = (target.centre_m[1] - rc[1]).atan2(target.centre_m[0] - rc[0]);
        let a = agvloc_fusion::sr_cdkf::wrap(bearing - pose[2]);
        let step = model.platform_step_rad;
        rec.events.push(Event {
            t_ns,
            reading: Reading::Platform(((a - hw.platform_zero_rad) / step).round() * step),
        });
    }
    // The back camera last: the front camera, the odometry and the IMU draw the same noise
    // with or without it (one camera and two are compared on the same data).
    if let Some(b) = back {
        // The back camera's platform gives way to the front one: it does not start a turn
        // while the front camera is turning or blocked.
        let mut front_blind: Vec<(f64, f64)> = rec
            .handovers
            .iter()
            .filter(|h| h.camera == front.camera && h.turn_s > 0.0)
            .map(|h| (h.t_s, h.t_s + h.turn_s))
            .collect();
        front_blind.extend_from_slice(front.occlusions);
        camera(&mut rec, &tr, aim, b, &front_blind, duration_s, model, rng);
    }
    rec.events.sort_by_key(|e| e.t_ns);
    rec
}

/// How often a platform decides when [`Aim::Hall`]'s rate is not a positive number, s.
const HANDOVER_DECIDE_DEFAULT_S: f64 = 0.2;

/// One camera's frames through vision (see [`simulate_chains`]): pushed into `rec.events`, and
/// its platform's hand-overs into `rec.handovers`.
#[allow(clippy::too_many_arguments)]
fn camera(
    rec: &mut Recording,
    tr: &Trajectory,
    aim: &Aim,
    chain: &Chain,
    others_blind: &[(f64, f64)],
    duration_s: f64,
    model: &SensorModel,
    rng: &mut ChaCha8Rng,
) {
    let hw = *chain.hardware;
    let belief = chain.belief;
    let actual = hw.mounting;
    let n = (duration_s * model.camera_hz).floor() as u64;
    // The renderer's noise: its own stream, drawn only when frames are rendered.
    let fixed = match aim {
        Aim::Fixed(t) => Some(**t),
        Aim::Hall { .. } => None,
    };
    let render = model.vision == VisionMode::Render && fixed.is_some();
    let render_seed = if render {
        rand_chacha::rand_core::Rng::next_u64(rng)
    } else {
        0
    };
    let mut renderer = fixed.filter(|_| render).map(|target| {
        let nominal = agvloc_fusion::camera::Camera {
            fx: model.focal_px,
            fy: model.focal_px,
            ..agvloc_fusion::camera::Camera::default()
        };
        // The real lens differs from its calibration by the residuals.
        let actual = hw.lens_as_built(&nominal);
        RenderedVision::new(
            nominal,
            actual,
            &target,
            belief.vision,
            model.platform_step_rad,
        )
    });
    // What the platform looks at: (the target, until when it is still turning to it, s).
    let mut looking: Option<(HallTarget, f64)> = fixed.map(|t| {
        (
            HallTarget {
                id: 1,
                placed: t,
                believed: t,
            },
            f64::NEG_INFINITY,
        )
    });
    // Where the platform points (its angle from the AGV's axis, rad) as of the last decision,
    // and the turn it is making: (from, to, start, end, s).
    let mut pointing: Option<f64> = None;
    let mut turn: Option<(f64, f64, f64, f64)> = None;
    let mut next_decision_s = f64::NEG_INFINITY;
    // The targets as the platform knows them (where the system believes they stand).
    let placements: Vec<_> = match aim {
        Aim::Hall { targets, .. } => targets.iter().map(HallTarget::placement).collect(),
        Aim::Fixed(_) => Vec::new(),
    };
    let mut vib = [0; 3].map(|_| GaussMarkov::new(rng, model.vibration_tau_s));
    let cam_dt = 1.0 / model.camera_hz;
    for k in 0..=n {
        let t_s = chain.offset_s + k as f64 * cam_dt;
        if t_s > duration_s + 1e-9 {
            break;
        }
        let t_ns = (t_s * 1e9).round() as u64;
        if let Aim::Hall {
            targets,
            handover,
            slew_radps,
            decide_every_s,
        } = aim
        {
            if t_s >= next_decision_s {
                let every = if decide_every_s.is_finite() && *decide_every_s > 0.0 {
                    *decide_every_s
                } else {
                    HANDOVER_DECIDE_DEFAULT_S
                };
                next_decision_s = t_s + every;
                // Where the head is now: part way through a turn, or where it pointed.
                let turning = turn.filter(|t| t_s < t.3);
                let now = match turning {
                    Some((a, b, t0, t1)) => {
                        Some(a + head_turn(a, b, hw.platform_zero_rad) * (t_s - t0) / (t1 - t0))
                    }
                    None => pointing,
                };
                // The platform node decides from the AGV's pose and motion and the mounting
                // it believes (the truth here: the fusion's estimate is millimetres from it,
                // the rule's steps are 7 cm of driving).
                let pose = rec.truth_at(t_ns);
                let b = belief.mounting.rotation_centre_body_m;
                let path =
                    agvloc_fusion::handover::camera_path(handover, &pose, &tr.twist_at(t_s), &b);
                let current = looking.map(|l| l.0.id);
                // It gives way while the other camera is blind and its own sees (the daemon's
                // platform node: waiting blind itself would gain nothing).
                let other_blind = others_blind.iter().any(|&(a, b)| t_s >= a && t_s < b);
                let own_blind =
                    turning.is_some() || chain.occlusions.iter().any(|&(a, b)| t_s >= a && t_s < b);
                let chosen = agvloc_fusion::handover::choose_giving_way(
                    handover,
                    &placements,
                    current,
                    &path,
                    other_blind && !own_blind,
                );
                if chosen != current {
                    let next = chosen
                        .and_then(|id| targets.iter().find(|t| t.id == id))
                        .copied();
                    let mut turn_s = 0.0;
                    if let Some(t) = next {
                        let bearing = t.placement().bearing_rad(&path[0], pose[2]);
                        if let Some(from) = now {
                            let angle = head_turn(from, bearing, hw.platform_zero_rad).abs();
                            turn_s = angle / slew_radps.max(1e-6);
                            turn = Some((from, bearing, t_s, t_s + turn_s));
                        }
                        pointing = Some(bearing);
                    }
                    rec.handovers.push(Handover {
                        camera: chain.camera,
                        t_s,
                        from: current,
                        to: chosen,
                        turn_s,
                    });
                    looking = next.map(|t| (t, t_s + turn_s));
                } else if let (Some((t, _)), None) = (looking, turning) {
                    // Following the target it looks at.
                    pointing = Some(t.placement().bearing_rad(&path[0], pose[2]));
                }
            }
        }
        let v: [f64; 3] = std::array::from_fn(|i| vib[i].step(rng, cam_dt));
        let white = [0; 3].map(|_| normal(rng));
        let hard = model.hard;
        // The frame is stamped t_ns; it was exposed a jitter away.
        let jitter = |sd: f64, rng: &mut ChaCha8Rng| if sd > 0.0 { sd * normal(rng) } else { 0.0 };
        let exposed_s = t_s + jitter(hard.exposure_jitter_s, rng);
        let at = |t: f64| (t.max(0.0) * 1e9).round() as u64;
        let Some((seen_target, turning_until)) = looking else {
            continue;
        };
        let target = seen_target.placed;
        let pose = rec.truth_at(at(exposed_s));
        let rc = actual.to_rotation_centre(&pose);
        let los = Vector2::new(rc[0], rc[1]) - target.centre_m;
        let d = los.norm();
        let bearing = los[1].atan2(los[0]);
        let alpha = agvloc_fusion::sr_cdkf::wrap(bearing - target.normal_rad);
        let occluded = chain.occlusions.iter().any(|&(a, b)| t_s >= a && t_s < b);
        if occluded
            || t_s < turning_until
            || d < model.range_m.0
            || d > model.range_m.1
            || alpha.abs() > model.max_view_rad
        {
            // Nothing to track: the next frame starts from a full-frame search.
            if let Some(r) = renderer.as_mut() {
                r.core.lose_track();
            }
            continue;
        }
        let (major, minor, yaw_sd) = model.vision_sd(d, alpha);
        let w = model.vision_white_fraction.sqrt();
        let c = (1.0 - model.vision_white_fraction).sqrt();
        let e = |i: usize| w * white[i] + c * v[i];
        let u = los / d;
        let u_perp = Vector2::new(-u[1], u[0]);
        // The platform turns the camera to the target; its reading is off by its zero, and
        // quantised.
        let platform = agvloc_fusion::sr_cdkf::wrap(bearing + std::f64::consts::PI - pose[2]);
        let step = model.platform_step_rad;
        // The angle used for this frame was read a little after the exposure.
        let read_s = exposed_s + hard.platform_timing_s.0 + jitter(hard.platform_timing_s.1, rng);
        let read_angle = if read_s == exposed_s {
            platform
        } else {
            let p = rec.truth_at(at(read_s));
            let rc = actual.to_rotation_centre(&p);
            let l = Vector2::new(rc[0], rc[1]) - target.centre_m;
            agvloc_fusion::sr_cdkf::wrap(l[1].atan2(l[0]) + std::f64::consts::PI - p[2])
        };
        let reading = ((read_angle - hw.platform_zero_rad) / step).round() * step;
        // The error ellipse, major axis along the line of sight.
        let rot = Rotation2::new(bearing).into_inner();
        let ellipse = rot * Matrix2::new(major * major, 0.0, 0.0, minor * minor) * rot.transpose();
        let vision = if let Some(r) = renderer.as_mut() {
            // The camera really moves by the vibration; the rest comes from the frame.
            let shake = u * (major * c * v[0]) + u_perp * (minor * c * v[1]);
            let centre = nalgebra::Vector3::new(rc[0] + shake[0], rc[1] + shake[1], 0.0);
            let yaw = bearing + std::f64::consts::PI + yaw_sd * c * v[2];
            // What the vision node reports, as deployed: the frame's own covariance. The
            // mount's vibration is common to all LEDs, so the residuals cannot see it; the
            // integrator measures it at standstill (`calibrate vibration`) and the fusion node
            // adds it (`vision_vibration_mm`, `vision_correlation`).
            let noise_seed = render_seed.wrapping_mul(1_000_003).wrapping_add(k);
            r.frame(t_ns, noise_seed, centre, yaw, reading)
        } else {
            let (bias, yaw_bias) = hw.vision_bias(&los);
            let mut err = u * (major * e(0)) + u_perp * (minor * e(1)) + bias;
            let mut yaw_err = 0.0;
            let (rate, (near, far), yaw_max) = hard.outliers;
            if rate > 0.0 && uniform(rng) < rate {
                // A wrong correspondence: the pose is off, the covariance does not know it.
                let dir = uniform(rng) * std::f64::consts::TAU;
                let size = near + (far - near) * uniform(rng);
                err += Vector2::new(dir.cos(), dir.sin()) * size;
                yaw_err = yaw_max * (2.0 * uniform(rng) - 1.0);
            }
            let yaw = pose[2] + yaw_sd * e(2) + yaw_bias + yaw_err
                - (reading - platform)
                - belief.vision.yaw_offset_rad;
            // Vision sees where the camera really is, through the lens as built, relative to
            // the target as it really stands, and places it through the target as the system
            // believes it stands (its placement error); the system corrects it as calibrated,
            // and its mounting carries what is left into the control centre.
            let seen = seen_through(
                &seen_target,
                &Vector3::new(rc[0] + err[0], rc[1] + err[1], yaw),
            );
            let mut cov = Matrix3::zeros();
            cov.fixed_view_mut::<2, 2>(0, 0).copy_from(&ellipse);
            cov[(2, 2)] = yaw_sd * yaw_sd + step * step / 12.0;
            Some(
                belief
                    .vision
                    .correction
                    .apply(&seen, &cov, &seen_target.believed.centre_m),
            )
        };
        if let Some((pose, cov)) = vision {
            rec.events.push(Event {
                t_ns,
                reading: Reading::Vision {
                    frame: k,
                    camera: chain.camera,
                    target: seen_target.id,
                    pose,
                    cov,
                },
            });
        }
    }
}

/// A pose `[x, y, θ]` relative to where `target` really stands, as vision reports it through
/// where the system believes the target stands. Exactly the pose itself for a target placed
/// where it is believed.
fn seen_through(target: &HallTarget, pose: &Vector3<f64>) -> Vector3<f64> {
    let (p, b) = (target.placed, target.believed);
    if p == b {
        return *pose;
    }
    let rel = Rotation2::new(-p.normal_rad) * (pose.fixed_rows::<2>(0) - p.centre_m);
    let world = b.centre_m + Rotation2::new(b.normal_rad) * rel;
    Vector3::new(
        world[0],
        world[1],
        agvloc_fusion::sr_cdkf::wrap(pose[2] + b.normal_rad - p.normal_rad),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A head turns the way its reading does not cross 0°/360°: the short way where that does
    /// not cross, the long way round where it would (as the daemon turns it).
    #[test]
    fn a_head_never_turns_across_its_zero() {
        let d = f64::to_radians;
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(head_turn(d(80.0), d(100.0), 0.0), d(20.0)));
        assert!(close(head_turn(d(100.0), d(80.0), 0.0), d(-20.0)));
        // Across the reading's zero: the long way.
        assert!(close(head_turn(d(-10.0), d(10.0), 0.0), d(-340.0)));
        assert!(close(head_turn(d(10.0), d(-10.0), 0.0), d(340.0)));
        // The zero is the head's, not the AGV's axis: 80° → 100° crosses a zero at 90°.
        assert!(close(head_turn(d(80.0), d(100.0), d(90.0)), d(-340.0)));
        assert!(close(head_turn(d(100.0), d(120.0), d(90.0)), d(20.0)));
    }

    fn recording(seed: u64) -> Recording {
        let tr = Trajectory::paper_fig15();
        let target = Target {
            centre_m: tr.target_m,
            normal_rad: 0.0,
        };
        simulate(
            &tr,
            &target,
            &[(30.0, 32.0)],
            55.0,
            &SensorModel::default(),
            seed,
        )
    }

    #[test]
    fn the_vision_model_has_the_papers_size_and_growth() {
        let m = SensorModel::default();
        let (major, minor, yaw) = m.vision_sd(6.0, 0.0);
        assert!((major - 0.002).abs() < 1e-12);
        assert!((yaw - 0.02f64.to_radians()).abs() < 1e-12);
        assert!(minor < major / 3.0, "depth is the worst axis: {minor}");
        // Eq. 11 grows it with distance (beyond the d² law) and with the view angle.
        let (far, _, _) = m.vision_sd(9.0, 0.0);
        assert!(far > 0.002 * 2.25, "{far}");
        let (_, oblique, _) = m.vision_sd(6.0, 40f64.to_radians());
        assert!(oblique > minor * 2.0);
        // Near, where Eq. 11's fit goes to zero, the physics floor holds.
        let (near, _, _) = m.vision_sd(3.5, 0.0);
        assert!((near - 0.002 * (3.5f64 / 6.0).powi(2)).abs() < 1e-12);
    }

    #[test]
    fn vision_errors_match_the_reported_covariance_and_are_correlated() {
        let r = recording(7);
        let mut n2 = Vec::new();
        let mut errs = Vec::new();
        for e in &r.events {
            if let Reading::Vision { pose, cov, .. } = e.reading {
                let truth = r.hardware.mounting.to_rotation_centre(&r.truth_at(e.t_ns));
                let d = (pose - truth).fixed_rows::<2>(0).into_owned();
                let c = cov.fixed_view::<2, 2>(0, 0).into_owned();
                let m = (d.transpose() * c.try_inverse().unwrap() * d)[(0, 0)];
                n2.push(m);
                errs.push(d);
            }
        }
        // 25 Hz, with 2 s occluded: 55·25 + 1 − 50 frames.
        assert_eq!(errs.len(), 55 * 25 + 1 - 50);
        // Mahalanobis² averages 2 (two dof), plus what the calibration residuals add.
        let mean = n2.iter().sum::<f64>() / n2.len() as f64;
        assert!((1.5..4.0).contains(&mean), "{mean}");
        // Successive errors are correlated (vibration), not white; but not frozen.
        let dm: Vec<_> = errs.windows(2).map(|w| w[1] - w[0]).collect();
        let var_d = dm.iter().map(|d| d.norm_squared()).sum::<f64>() / dm.len() as f64;
        let mean_e = errs.iter().sum::<Vector2<f64>>() / errs.len() as f64;
        let var_e = errs
            .iter()
            .map(|e| (e - mean_e).norm_squared())
            .sum::<f64>()
            / errs.len() as f64;
        // White noise would give var(Δ) = 2 var(e).
        assert!(
            var_d < 1.6 * var_e && var_d > 0.3 * var_e,
            "{var_d} vs {var_e}"
        );
    }

    #[test]
    fn the_same_seed_gives_the_same_recording_and_another_does_not() {
        let (a, b, c) = (recording(1), recording(1), recording(2));
        assert_eq!(a.events, b.events);
        assert_ne!(a.events, c.events);
        // The rates: camera 25 Hz (less 2 s), odometry 10 Hz, IMU 60 Hz, platform 10 Hz.
        let count = |f: fn(&Reading) -> bool| a.events.iter().filter(|e| f(&e.reading)).count();
        assert_eq!(count(|r| matches!(r, Reading::Wheels { .. })), 550);
        assert_eq!(count(|r| matches!(r, Reading::YawRate(_))), 3300);
        assert_eq!(count(|r| matches!(r, Reading::Platform(_))), 551);
    }
}
