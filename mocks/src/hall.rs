//! The simulated hall played as device traffic in real time (`agvloc mock hall`): one world
//! model, every device on its real wire, for the deployed daemon (`agvloc run`) to localise
//! from, and the ground truth beside it for anyone to score what the PLC reads.
//!
//! - **The world** ([`HallWorld`]) is `agvloc sim`'s, for the same seed: the AGV as built and
//!   as calibrated ([`crate::calibration::calibrated_agv`], the same draw as `sim --vision
//!   render`), the paper's Fig. 15 path after 5 s of standstill, the hall's target, the
//!   sensors' error models of [`crate::sensors`] (wheels, gyro; nothing is added or tuned here).
//! - **The platform**: a Pelco-D head ([`crate::platform::SimHead`]) on a pseudo-terminal. Its
//!   pan follows the commands the platform node's servo sends, and the camera looks where the
//!   head really points: the AGV's true yaw plus the pan plus the platform's zero as mounted.
//! - **The camera**: Aravis's fake GigE Vision device ([`crate::gv_camera`], feature
//!   `aravis`), each frame rendered at the true pose of the camera at its mid-exposure (from
//!   the device's timestamp), through the lens as built, with the mount's vibration of the
//!   sensor model (a Gauss–Markov process, as `sim --vision render` draws it), and dark while
//!   the target is blocked.
//! - **The IMU**: XBus ([`crate::imu::SimImu`]) on a pseudo-terminal, sampling the simulated
//!   gyro (truth + turn-on bias + in-run bias walk + white noise) at its own clock (its sample
//!   counter runs 40 ppm fast).
//! - **The PLC**: one telegram per 100 ms cycle over UDP, each carrying the wheel speeds
//!   counted over the cycle before it and the steering read at its time, with its own
//!   millisecond timer (an offset and a 30 ppm drift against the PC).
//! - **Events** of the scenario ([`HallScenario`]) happen at known times: the target blocked,
//!   the IMU unplugged and replugged, the PLC stopped and resumed with a jump in its sequence,
//!   the camera stopped and restarted, garbage on the serial lines.
//!
//! Times: world time 0 is the hall's start, `t0_ns` on agvloc's clock (`CLOCK_MONOTONIC`);
//! the truth file carries agvloc's clock in ms, as registers 10–11 carry the pose time.

use crate::calibration::{calibrated_agv, hall_target, Agv, Method, Procedure};
use crate::sensors::{Reading, Recording, SensorModel, VisionMode};
use crate::sim::{kinematic_recording, Pipelines, Scenario, OUTAGE_PATH_S, SETTLE_S};
use agvloc_fusion::camera::Camera;
use agvloc_fusion::files::CalibrationFile;
use agvloc_fusion::pnp::Pose;
use agvloc_fusion::sr_cdkf::wrap;
use agvloc_fusion::target::Target as LedTarget;
use nalgebra::{Vector2, Vector3};
use std::ops::Sub;

/// What happens in the hall while it plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HallScenario {
    /// The path, every device well.
    Nominal,
    /// The target blocked for 6 s while backing along the curve (`sim`'s target-loss window).
    TargetBlocked,
    /// The IMU's cable pulled for 5 s, then plugged in again.
    ImuUnplug,
    /// The PLC sends nothing for 2 s, then resumes with its sequence number 500 ahead.
    PlcStop,
    /// The camera stops streaming (its device gone) for 3 s, then is back.
    CameraRestart,
    /// Half a second of garbage bytes on the IMU's and the platform's serial lines.
    SerialGarbage,
}

named_variants!(
    HallScenario,
    "hall scenario",
    [
        ("nominal", Nominal),
        ("target-blocked", TargetBlocked),
        ("imu-unplug", ImuUnplug),
        ("plc-stop", PlcStop),
        ("camera-restart", CameraRestart),
        ("serial-garbage", SerialGarbage),
    ]
);

impl HallScenario {
    /// Its events, world time (s), in order.
    pub fn events(self) -> Vec<(f64, Happening)> {
        // Faults come 10 s into the path (15 s of world time), when the AGV has been driving for
        // a while and the fusion has long settled.
        let at = SETTLE_S + 10.0;
        match self {
            HallScenario::Nominal => Vec::new(),
            HallScenario::TargetBlocked => vec![
                (SETTLE_S + OUTAGE_PATH_S.0, Happening::TargetBlocked),
                (SETTLE_S + OUTAGE_PATH_S.1, Happening::TargetVisible),
            ],
            HallScenario::ImuUnplug => vec![
                (at, Happening::ImuUnplugged),
                (at + 5.0, Happening::ImuReplugged),
            ],
            HallScenario::PlcStop => vec![
                (at, Happening::PlcStopped),
                (at + 2.0, Happening::PlcResumed { seq_jump: 500 }),
            ],
            HallScenario::CameraRestart => vec![
                (at, Happening::CameraStopped),
                (at + 3.0, Happening::CameraStarted),
            ],
            HallScenario::SerialGarbage => (0..10)
                .map(|k| (at + 0.05 * f64::from(k), Happening::Garbage { bytes: 512 }))
                .collect(),
        }
    }
}

/// One event of a scenario.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Happening {
    /// Nothing of the target is in view from now on.
    TargetBlocked,
    /// The target is in view again.
    TargetVisible,
    /// The IMU's cable is pulled.
    ImuUnplugged,
    /// The IMU is plugged in again (a new pseudo-terminal behind the same path).
    ImuReplugged,
    /// The PLC sends nothing from now on.
    PlcStopped,
    /// The PLC sends again, its sequence number this far ahead.
    PlcResumed {
        /// Telegrams skipped in the sequence beyond those not sent.
        seq_jump: u32,
    },
    /// The camera's device is gone.
    CameraStopped,
    /// The camera's device is back.
    CameraStarted,
    /// Random bytes on the IMU's and the platform's serial lines.
    Garbage {
        /// Bytes per line.
        bytes: usize,
    },
}

impl Happening {
    /// Its name in the events file.
    pub fn name(&self) -> &'static str {
        match self {
            Happening::TargetBlocked => "target_blocked",
            Happening::TargetVisible => "target_visible",
            Happening::ImuUnplugged => "imu_unplugged",
            Happening::ImuReplugged => "imu_replugged",
            Happening::PlcStopped => "plc_stopped",
            Happening::PlcResumed { .. } => "plc_resumed",
            Happening::CameraStopped => "camera_stopped",
            Happening::CameraStarted => "camera_started",
            Happening::Garbage { .. } => "serial_garbage",
        }
    }
}

/// The head's zero points this far from the AGV's forward axis, degrees: the camera works
/// looking forward, at mid-range of the head's soft limits (0–359.99°), so that the servo never
/// has to cross a limit while it follows the target (an installation rule, docs/commissioning.md).
pub const HEAD_MOUNT_DEG: f64 = 180.0;

/// The longest hall, s (4 h): its truth and schedules are computed ahead.
pub const LONGEST_HALL_S: f64 = 14_400.0;

/// Rehearsals up to this long draw the sensors exactly as `sim --vision render` does, s.
pub const LONGEST_RENDERED_S: f64 = 120.0;

/// The PLC's timer against the PC: its value at world time 0, ms, and its drift (relative). An
/// assumption: a free-running PLC timer from a crystal of ±50 ppm.
pub const PLC_CLOCK: (u32, f64) = (1_234_567, 30e-6);

/// The simulated hall: the world of one seed and what its sensors report.
#[derive(Debug, Clone)]
pub struct HallWorld {
    /// The scenario.
    pub scenario: HallScenario,
    /// The AGV as built and calibrated.
    pub agv: Agv,
    /// The sensors' readings along the path (the wheels and the gyro are played from it) and
    /// the truth every millisecond.
    pub recording: Recording,
    /// How long it plays, s.
    pub duration_s: f64,
    /// The LED target in the world (the calibrated placement).
    pub target: LedTarget,
    /// The camera as calibrated in the lab (what agvloc is told).
    pub nominal_camera: Camera,
    /// The camera as built (what renders the frames).
    pub actual_camera: Camera,
    /// The events, world time.
    pub events: Vec<(f64, Happening)>,
    /// The gyro's samples (time s, rad/s), in order.
    gyro: Vec<(f64, f64)>,
}

/// One telegram's content as the PLC reads its wheels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WheelReading {
    /// World time the PLC sends it, s.
    pub t_s: f64,
    /// Steering angles FL FR RL RR, rad.
    pub steer_rad: [f64; 4],
    /// Wheel speeds over the cycle before, m/s.
    pub speed_mps: [f64; 4],
}

impl HallWorld {
    /// The hall of `seed` playing `scenario` for `duration_s` (default: the whole path, 60 s).
    pub fn new(
        seed: u64,
        scenario: HallScenario,
        duration_s: Option<f64>,
    ) -> Result<Self, agvloc_fusion::calibration::CalibrationError> {
        // The AGV of `sim --vision render` for this seed: the same draw and calibration.
        let base = Scenario::PaperKinematic.model(&SensorModel::default(), seed);
        let render = SensorModel {
            vision: VisionMode::Render,
            ..base
        };
        let mut agv = calibrated_agv(&render, Method::Agvloc, &Procedure::default(), seed)?;
        // The wheels and the gyro exactly as `sim --vision render` draws them for this seed
        // (its vision is rendered live instead, at the head's real pan). A rehearsal longer
        // than `sim`'s (a soak: the path, then standing) draws them with the modelled vision,
        // which skips rendering what is not used: the same models, another noise realisation.
        let long = duration_s.is_some_and(|d| d > LONGEST_RENDERED_S);
        if long {
            agv.model.vision = VisionMode::Model;
        }
        let (recording, end) = kinematic_recording(
            Scenario::PaperKinematic,
            &agv,
            duration_s.map(|d| d - SETTLE_S),
        );
        agv.model.vision = VisionMode::Render;
        let nominal_camera = Camera {
            fx: render.focal_px,
            fy: render.focal_px,
            ..Camera::default()
        };
        let hw = agv.hardware;
        let actual_camera = Camera {
            fx: nominal_camera.fx * (1.0 + hw.focal_err),
            fy: nominal_camera.fy * (1.0 + hw.focal_err),
            cx: nominal_camera.cx + hw.pp_err * nominal_camera.fx,
            ..nominal_camera
        };
        let gyro = recording
            .events
            .iter()
            .filter_map(|e| match e.reading {
                Reading::YawRate(w) => Some((e.t_ns as f64 * 1e-9, w)),
                _ => None,
            })
            .collect();
        Ok(Self {
            scenario,
            events: scenario
                .events()
                .into_iter()
                .filter(|(t, _)| *t < end)
                .collect(),
            target: world_target(),
            agv,
            recording,
            duration_s: end,
            nominal_camera,
            actual_camera,
            gyro,
        })
    }

    /// The control centre's true pose `[x, y, yaw]` at world time `t_s`.
    pub fn truth(&self, t_s: f64) -> Vector3<f64> {
        self.recording.truth_at((t_s.max(0.0) * 1e9).round() as u64)
    }

    /// The gyro's reading at world time `t_s` (the last sample taken by then), rad/s.
    pub fn yaw_rate(&self, t_s: f64) -> f64 {
        let k = self.gyro.partition_point(|(t, _)| *t <= t_s);
        self.gyro.get(k.saturating_sub(1)).map_or(0.0, |(_, w)| *w)
    }

    /// The PLC's telegrams: the wheels as the sensor model reads them.
    pub fn wheels(&self) -> Vec<WheelReading> {
        self.recording
            .events
            .iter()
            .filter_map(|e| match e.reading {
                Reading::Wheels {
                    steer_rad,
                    speed_mps,
                } => Some(WheelReading {
                    t_s: e.t_ns as f64 * 1e-9,
                    steer_rad,
                    speed_mps,
                }),
                _ => None,
            })
            .collect()
    }

    /// Whether the target is blocked at world time `t_s`.
    pub fn blocked(&self, t_s: f64) -> bool {
        let mut blocked = false;
        for (t, h) in &self.events {
            if *t > t_s {
                break;
            }
            match h {
                Happening::TargetBlocked => blocked = true,
                Happening::TargetVisible => blocked = false,
                _ => {}
            }
        }
        blocked
    }

    /// The platform's true angle from the AGV's axis towards the target at world time `t_s`,
    /// rad (where a perfect servo would point).
    pub fn bearing_to_target(&self, t_s: f64) -> f64 {
        let pose = self.truth(t_s);
        let rc = self.agv.hardware.mounting.to_rotation_centre(&pose);
        let c = self.target.centre_m;
        wrap((c[1] - rc[1]).atan2(c[0] - rc[0]) - pose[2])
    }

    /// What the head reports when it points at the target at world time `t_s`, degrees in
    /// [0, 360) (its reading is the true angle less the platform's zero as mounted and less
    /// [`HEAD_MOUNT_DEG`]).
    pub fn head_reading_deg(&self, t_s: f64) -> f64 {
        (self.bearing_to_target(t_s) - self.agv.hardware.platform_zero_rad)
            .to_degrees()
            .sub(HEAD_MOUNT_DEG)
            .rem_euclid(360.0)
    }

    /// The camera's pose at world time `t_s` with the head reading `head_deg`, shaken by the
    /// vibration `vib` (three unit Gauss–Markov values: along, across the line of sight, yaw),
    /// or `None` while the target is blocked.
    pub fn camera_pose(&self, t_s: f64, head_deg: f64, vib: [f64; 3]) -> Option<Pose> {
        if self.blocked(t_s) {
            return None;
        }
        let model = &self.agv.model;
        let pose = self.truth(t_s);
        let rc = self.agv.hardware.mounting.to_rotation_centre(&pose);
        let los = Vector2::new(rc[0], rc[1]) - self.target.centre_m.xy();
        let d = los.norm().max(0.1);
        let bearing = los[1].atan2(los[0]);
        let alpha = wrap(bearing - hall_target().normal_rad);
        let (major, minor, yaw_sd) = model.vision_sd(d, alpha);
        // The vibration part of the vision model (`sensors`' render mode moves the camera by it).
        let c = (1.0 - model.vision_white_fraction).sqrt();
        let u = los / d;
        let u_perp = Vector2::new(-u[1], u[0]);
        let shake = u * (major * c * vib[0]) + u_perp * (minor * c * vib[1]);
        let centre = Vector3::new(rc[0] + shake[0], rc[1] + shake[1], 0.0);
        let platform =
            (head_deg + HEAD_MOUNT_DEG).to_radians() + self.agv.hardware.platform_zero_rad;
        let yaw = pose[2] + platform + yaw_sd * c * vib[2];
        Some(Pose::looking(centre, yaw, 0.0, 0.0))
    }

    /// What agvloc is told: the calibration file of this AGV (the vision's corrections and the
    /// rotation centre on the AGV, as `calibrate` writes them).
    pub fn calibration(&self) -> CalibrationFile {
        let mut vision = self.agv.belief.vision;
        // The yaw offset the calibration measures includes the head's mounting.
        vision.yaw_offset_rad = wrap(vision.yaw_offset_rad + HEAD_MOUNT_DEG.to_radians());
        CalibrationFile {
            vision,
            rotation_centre_body_m: Some(self.agv.belief.mounting.rotation_centre_body_m),
        }
    }

    /// The fusion settings an integrator runs this AGV with (its measured vibration), as `sim`
    /// runs agvloc.
    pub fn pipelines(&self) -> Pipelines {
        Pipelines::for_agv(&self.agv)
    }

    /// The truth file: `t_ms,x_mm,y_mm,yaw_deg` every 10 ms, the time on agvloc's clock
    /// (world time 0 at `t0_ns`).
    pub fn truth_csv(&self, t0_ns: u64) -> String {
        let mut s = String::from("t_ms,x_mm,y_mm,yaw_deg\n");
        let n = (self.duration_s * 100.0).floor() as u64;
        for k in 0..=n {
            let t_s = k as f64 * 0.01;
            let p = self.truth(t_s);
            let t_ms = t0_ns as f64 * 1e-6 + t_s * 1e3;
            s += &format!(
                "{t_ms:.3},{:.4},{:.4},{:.6}\n",
                p[0] * 1e3,
                p[1] * 1e3,
                p[2].to_degrees()
            );
        }
        s
    }
}

/// What `mock hall --write-config` writes beside the run file: the files it names.
pub const CONFIG_FILES: [&str; 4] = [
    "hall-camera.toml",
    "hall-target.toml",
    "hall-calibration.toml",
    "hall-agv.toml",
];

/// The camera's sensor window that follows the target, pixels: 16 LEDs at 3.5 m span about
/// 0.8 m (870 px at the lens's 3826 px); the window keeps the frames small and the rate high.
pub const FOLLOW_WINDOW_PX: [u32; 2] = [1280, 1024];

/// Where the daemon's files and ports are, for [`HallWorld::config_files`].
#[derive(Debug, Clone, PartialEq)]
pub struct DaemonSetup {
    /// The gateway's address (loopback for a rehearsal).
    pub gateway_bind: std::net::SocketAddr,
    /// The black box's folder, if it records.
    pub blackbox: Option<std::path::PathBuf>,
    /// The bus domain.
    pub domain: String,
}

impl HallWorld {
    /// The `agvloc.toml` that points `agvloc run` at the hall's devices, and the files it
    /// names ([`CONFIG_FILES`], relative to it): the camera as calibrated in the lab, the target
    /// as placed, this AGV's calibration, its wheels; the fusion configured as `sim` runs it
    /// (the vibration as measured at standstill, 60 Hz).
    pub fn config_files(&self, hall: &HallSetup, daemon: &DaemonSetup) -> Vec<(String, String)> {
        let p = self.pipelines();
        let (mm, deg) = p.agvloc_vision_vibration;
        let c = p.agvloc_vision_correlation;
        let camera = match &hall.camera_address {
            Some(a) => format!(
                "[camera]\n\
                 device = {a:?}               # the mock GigE Vision camera (production: its id or address)\n\
                 pixel_format = \"Mono8\"\n\
                 exposure_us = {EXPOSURE_US}\n\
                 gain_db = 0\n\
                 frame_rate_hz = {}\n\
                 follow_window = [{}, {}]     # a sensor window around the target keeps the rate up\n\n",
                hall.camera_rate_hz, FOLLOW_WINDOW_PX[0], FOLLOW_WINDOW_PX[1]
            ),
            None => String::new(),
        };
        let blackbox = match &daemon.blackbox {
            Some(d) => format!(
                "\n[blackbox]\ndir = {:?}\nmax_total_mib = 2048\nframe_every = 5\n",
                d.display().to_string()
            ),
            None => String::new(),
        };
        let run = format!(
            "# Written by `agvloc mock hall --seed {seed} --scenario {scenario}`: `agvloc run` on the\n\
             # simulated hall's devices (docs/commissioning.md).\n\
             domain = {domain:?}\n\n\
             [platform]\n\
             port = {platform:?}\n\
             track = true                 # the servo keeps the target centred; the head really turns\n\n\
             [imu]\n\
             port = {imu:?}\n\
             rate_hz = 60\n\n\
             [plc]\n\
             listen = \"udp://{plc}\"\n\
             allow_source = [\"127.0.0.1\", \"::1\"]\n\
             geometry = \"hall-agv.toml\"\n\n\
             {camera}\
             [vision]\n\
             camera = \"hall-camera.toml\"\n\
             target = \"hall-target.toml\"\n\
             calibration = \"hall-calibration.toml\"\n\
             platform_step_deg = 0.01\n\n\
             [fusion]\n\
             rate_hz = 60\n\
             calibration = \"hall-calibration.toml\"\n\
             # As `agvloc calibrate vibration` measured them on this AGV at standstill.\n\
             vision_vibration_mm = {mm}\n\
             vision_vibration_deg = {deg}\n\
             vision_correlation = [{share}, {tau}]\n\n\
             [gateway]\n\
             bind = \"{gateway}\"\n\
             calibrated = true\n\
             {blackbox}",
            seed = self.agv.seed,
            scenario = self.scenario,
            domain = daemon.domain,
            platform = hall.platform_link.display().to_string(),
            imu = hall.imu_link.display().to_string(),
            plc = hall.plc_to,
            share = c.share,
            tau = c.tau_s,
            gateway = daemon.gateway_bind,
        );
        let mut wheels = String::from(
            "# The simulated AGV's wheels (x forward, y left of the control centre).\n",
        );
        for w in &self.recording.geometry.wheels {
            wheels += &format!(
                "\n[[wheel]]\nname = \"{}\"\nx_mm = {:.1}\ny_mm = {:.1}\n",
                w.name,
                w.x_m * 1e3,
                w.y_m * 1e3
            );
        }
        vec![
            ("agvloc.toml".into(), run),
            (
                CONFIG_FILES[0].into(),
                agvloc_fusion::files::camera_toml(&self.nominal_camera),
            ),
            (
                CONFIG_FILES[1].into(),
                agvloc_fusion::files::target_toml(&self.target),
            ),
            (
                CONFIG_FILES[2].into(),
                agvloc_fusion::files::calibration_toml(&self.calibration()),
            ),
            (CONFIG_FILES[3].into(), wheels),
        ]
    }
}

/// The hall's LED target in the world: the reference target turned to face along the hall
/// target's normal, at its centre (as `sim --vision render` places it).
pub fn world_target() -> LedTarget {
    crate::sensors::led_target(&hall_target())
}

/// The mount's vibration: three unit Gauss–Markov processes (along, across the line of sight,
/// yaw; [`crate::sensors::GaussMarkov`]), stepped at the frames' own spacing.
#[derive(Debug, Clone)]
#[cfg_attr(not(feature = "aravis"), allow(dead_code))]
struct Vibration {
    value: [crate::sensors::GaussMarkov; 3],
    last_t_s: Option<f64>,
    rng: rand_chacha::ChaCha8Rng,
}

#[cfg_attr(not(feature = "aravis"), allow(dead_code))]
impl Vibration {
    fn new(seed: u64, tau_s: f64) -> Self {
        use rand_chacha::rand_core::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x4841_4c4c);
        let value = [0; 3].map(|_| crate::sensors::GaussMarkov::new(&mut rng, tau_s));
        Self {
            value,
            last_t_s: None,
            rng,
        }
    }

    fn at(&mut self, t_s: f64) -> [f64; 3] {
        let dt = self.last_t_s.map_or(0.0, |l| (t_s - l).max(0.0));
        self.last_t_s = Some(t_s);
        let rng = &mut self.rng;
        self.value.each_mut().map(|v| v.step(rng, dt))
    }
}

/// Where the played hall puts its devices.
#[derive(Debug, Clone, PartialEq)]
pub struct HallSetup {
    /// The platform's and the IMU's stable paths (symlinks to their pseudo-terminals).
    pub platform_link: std::path::PathBuf,
    /// See `platform_link`.
    pub imu_link: std::path::PathBuf,
    /// Where the PLC sends its telegrams (UDP).
    pub plc_to: std::net::SocketAddr,
    /// The camera's GigE Vision address (`None`: no camera).
    pub camera_address: Option<String>,
    /// The camera's serial number.
    pub camera_serial: String,
    /// The camera's frame rate at start, Hz.
    pub camera_rate_hz: f64,
}

/// What happened while the hall played.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HallSummary {
    /// Telegrams sent.
    pub telegrams: u64,
    /// Camera frames served.
    pub frames: u64,
    /// The events as they happened: world time (s), agvloc's clock (ns), what.
    pub events: Vec<(f64, u64, Happening)>,
    /// World time played, s.
    pub played_s: f64,
    /// How long the camera took to draw a frame after stamping it, µs: fastest and median
    /// (the mock's readout latency; `None` without a camera).
    pub fill_us: Option<(u32, u32)>,
}

/// Why the hall could not play.
#[derive(Debug, thiserror::Error)]
pub enum HallError {
    /// A pseudo-terminal.
    #[error("hall: {0}")]
    Pty(#[from] crate::pty::PtyError),
    /// The PLC's socket.
    #[error("hall: the PLC's socket: {0}")]
    Socket(#[from] std::io::Error),
    /// The camera.
    #[error("hall: {0}")]
    Camera(String),
}

/// The hall playing: every device live, the clock running.
pub struct HallRun {
    world: std::sync::Arc<HallWorld>,
    setup: HallSetup,
    t0: std::time::Instant,
    t0_ns: u64,
    head: crate::serial_device::DeviceThread<crate::platform::SimHead>,
    imu: crate::serial_device::DeviceThread<crate::imu::SimImu>,
    #[cfg(feature = "aravis")]
    camera: Option<crate::gv_camera::MockGvCamera>,
    frames_before: u64,
    #[cfg_attr(not(feature = "aravis"), allow(dead_code))]
    vibration: std::sync::Arc<std::sync::Mutex<Vibration>>,
    socket: std::net::UdpSocket,
    wheels: Vec<WheelReading>,
    next_wheel: usize,
    seq: u32,
    plc_stopped: bool,
    next_event: usize,
    garbage: rand_chacha::ChaCha8Rng,
    summary: HallSummary,
}

/// agvloc's clock now, ns.
fn mono_ns() -> u64 {
    use agvloc_bus::clock::Clock;
    agvloc_bus::clock::MonotonicClock.now_ns()
}

impl HallRun {
    /// Starts the devices of `world` as `setup` says; world time 0 is now.
    pub fn start(world: HallWorld, setup: HallSetup) -> Result<Self, HallError> {
        use crate::serial_device::DeviceThread;
        use rand_chacha::rand_core::SeedableRng;
        let world = std::sync::Arc::new(world);
        let t0 = std::time::Instant::now();
        let t0_ns = mono_ns();
        let mut head = crate::platform::SimHead::new(crate::platform::HeadConfig::default());
        // The head parked pointing at the target (where the last run left it).
        head.set_pan_deg(world.head_reading_deg(0.0));
        let head = DeviceThread::spawn(head, &setup.platform_link)?;
        let mut imu = crate::imu::SimImu::new(crate::imu::ImuConfig::default());
        let w = world.clone();
        imu.set_rate_source(crate::imu::RateSource(std::sync::Arc::new(move |at| {
            w.yaw_rate(at.saturating_duration_since(t0).as_secs_f64())
        })));
        let imu = DeviceThread::spawn(imu, &setup.imu_link)?;
        let socket = std::net::UdpSocket::bind(if setup.plc_to.is_ipv6() {
            std::net::SocketAddr::from((std::net::Ipv6Addr::LOCALHOST, 0))
        } else {
            std::net::SocketAddr::from((std::net::Ipv4Addr::LOCALHOST, 0))
        })?;
        let tau = world.agv.model.vibration_tau_s;
        let seed = world.agv.seed;
        let mut run = Self {
            wheels: world.wheels(),
            vibration: std::sync::Arc::new(std::sync::Mutex::new(Vibration::new(seed, tau))),
            world,
            setup,
            t0,
            t0_ns,
            head,
            imu,
            #[cfg(feature = "aravis")]
            camera: None,
            frames_before: 0,
            socket,
            next_wheel: 0,
            seq: 0,
            plc_stopped: false,
            next_event: 0,
            garbage: rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x6761_7262),
            summary: HallSummary::default(),
        };
        run.start_camera()?;
        Ok(run)
    }

    /// World time 0 on agvloc's clock, ns.
    pub fn t0_ns(&self) -> u64 {
        self.t0_ns
    }

    /// The world.
    pub fn world(&self) -> &HallWorld {
        &self.world
    }

    /// The platform's pseudo-terminal path.
    pub fn platform_path(&self) -> &std::path::Path {
        self.head.path()
    }

    /// The IMU's pseudo-terminal path.
    pub fn imu_path(&self) -> &std::path::Path {
        self.imu.path()
    }

    /// The head's pan now, degrees.
    pub fn head_deg(&self) -> Option<f64> {
        self.head.with(|h| h.pan_deg())
    }

    #[cfg(feature = "aravis")]
    fn start_camera(&mut self) -> Result<(), HallError> {
        use crate::gv_camera::{FrameTime, MockCameraConfig, MockGvCamera};
        let Some(address) = self.setup.camera_address.clone() else {
            return Ok(());
        };
        let world = self.world.clone();
        let head = self.head.shared();
        let vibration = self.vibration.clone();
        let t0_ns = self.t0_ns;
        // The fake device stamps frames on the wall clock: carried onto agvloc's clock once.
        let wall_ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as i128);
        let wall_minus_mono = wall_ns - i128::from(mono_ns());
        let source = move |f: &FrameTime| {
            let mid_ns = i128::from(f.device_ns) - wall_minus_mono
                + i128::from(f.exposure_us) * 500
                - i128::from(t0_ns);
            let t_s = mid_ns as f64 * 1e-9;
            let pan = head
                .lock()
                .map_or(0.0, |mut h| h.pan_deg_at(std::time::Instant::now()));
            let vib = vibration.lock().map_or([0.0; 3], |mut v| v.at(t_s));
            world.camera_pose(t_s, pan, vib)
        };
        let w = &self.world;
        let camera = MockGvCamera::start(MockCameraConfig {
            address,
            serial: self.setup.camera_serial.clone(),
            camera: w.actual_camera,
            target: w.target.clone(),
            views: Vec::new(),
            frames_per_view: 1,
            source: Some(Box::new(source)),
            render: crate::render::RenderConfig {
                seed: w.agv.seed.wrapping_mul(1_000_003),
                jitter_px: 0.0,
                noise_everywhere: false,
                ..crate::render::RenderConfig::default()
            },
            reference_exposure_us: EXPOSURE_US,
            noise_frames: 1,
            frame_rate_hz: self.setup.camera_rate_hz,
            lost_packet_ratio: 0.0,
            bright_at_m: None,
        })
        .map_err(|e| HallError::Camera(e.to_string()))?;
        self.camera = Some(camera);
        Ok(())
    }

    #[cfg(not(feature = "aravis"))]
    fn start_camera(&mut self) -> Result<(), HallError> {
        match self.setup.camera_address {
            None => Ok(()),
            Some(_) => Err(HallError::Camera(
                "the camera needs the mock GigE Vision camera (feature aravis)".into(),
            )),
        }
    }

    fn stop_camera(&mut self) {
        #[cfg(feature = "aravis")]
        if let Some(c) = self.camera.take() {
            self.frames_before += c.frames();
        }
    }

    fn frames(&self) -> u64 {
        #[cfg(feature = "aravis")]
        let now = self.camera.as_ref().map_or(0, |c| c.frames());
        #[cfg(not(feature = "aravis"))]
        let now = 0;
        self.frames_before + now
    }

    /// World time now, s.
    pub fn now_s(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    fn send_telegram(&mut self, w: &WheelReading) {
        use agvloc_protocols::plc_telegram::{encode, mode, Telegram};
        let moving = w.speed_mps.iter().any(|v| *v != 0.0);
        let t = Telegram {
            seq: self.seq,
            // The timer wraps at 2^32 ms, as the PLC's does.
            plc_time_ms: PLC_CLOCK.0.wrapping_add(
                ((w.t_s * 1e3 * (1.0 + PLC_CLOCK.1)).round() as u64 & 0xFFFF_FFFF) as u32,
            ),
            mode: if moving {
                mode::STEER
            } else {
                mode::STANDSTILL
            },
            status: 0,
            steer_deg: w.steer_rad.map(|a| a.to_degrees() as f32),
            speed_mps: w.speed_mps.map(|v| v as f32),
        };
        self.seq = self.seq.wrapping_add(1);
        if self.socket.send_to(&encode(&t), self.setup.plc_to).is_ok() {
            self.summary.telegrams += 1;
        }
    }

    fn happen(&mut self, h: Happening) -> Result<(), HallError> {
        match h {
            // The camera's source reads the world's blocking by time.
            Happening::TargetBlocked | Happening::TargetVisible => {}
            Happening::ImuUnplugged => self.imu.unplug(),
            Happening::ImuReplugged => self.imu.replug(),
            Happening::PlcStopped => self.plc_stopped = true,
            Happening::PlcResumed { seq_jump } => {
                self.plc_stopped = false;
                self.seq = self.seq.wrapping_add(seq_jump);
            }
            Happening::CameraStopped => self.stop_camera(),
            Happening::CameraStarted => self.start_camera()?,
            Happening::Garbage { bytes } => {
                use rand_chacha::rand_core::Rng;
                for line in 0..2 {
                    let mut b = vec![0u8; bytes];
                    self.garbage.fill_bytes(&mut b);
                    if line == 0 {
                        self.imu.inject(b);
                    } else {
                        self.head.inject(b);
                    }
                }
            }
        }
        Ok(())
    }

    /// Does what is due by now; returns how long until the next thing is due (`None`: the
    /// hall has played to its end).
    pub fn step(&mut self) -> Result<Option<std::time::Duration>, HallError> {
        let now = self.now_s();
        if now >= self.world.duration_s {
            return Ok(None);
        }
        while let Some(&(t, h)) = self.world.events.get(self.next_event) {
            if t > now {
                break;
            }
            self.next_event += 1;
            self.happen(h)?;
            let at_ns = self.t0_ns + (t * 1e9).round() as u64;
            self.summary.events.push((t, at_ns, h));
        }
        while let Some(w) = self.wheels.get(self.next_wheel).copied() {
            if w.t_s > now {
                break;
            }
            self.next_wheel += 1;
            if self.plc_stopped {
                // Not sent, not counted: the PLC's own sequence goes on.
                self.seq = self.seq.wrapping_add(1);
            } else {
                self.send_telegram(&w);
            }
        }
        let next = [
            self.world.events.get(self.next_event).map(|e| e.0),
            self.wheels.get(self.next_wheel).map(|w| w.t_s),
            Some(self.world.duration_s),
        ]
        .into_iter()
        .flatten()
        .fold(f64::INFINITY, f64::min);
        Ok(Some(std::time::Duration::from_secs_f64(
            (next - now).clamp(0.0, 0.05),
        )))
    }

    /// Plays until the end or until `stop()` says so.
    pub fn run(&mut self, stop: &dyn Fn() -> bool) -> Result<HallSummary, HallError> {
        while !stop() {
            match self.step()? {
                Some(wait) => std::thread::sleep(wait),
                None => break,
            }
        }
        Ok(self.summary())
    }

    /// What happened so far.
    pub fn summary(&self) -> HallSummary {
        #[cfg(feature = "aravis")]
        let fill_us = self.camera.as_ref().and_then(|c| c.fill_us());
        #[cfg(not(feature = "aravis"))]
        let fill_us = None;
        HallSummary {
            fill_us,
            frames: self.frames(),
            played_s: self.now_s().min(self.world.duration_s),
            ..self.summary.clone()
        }
    }
}

/// The camera's exposure, µs: the renderer's LED peaks (230 DN) are drawn at it.
pub const EXPOSURE_US: f64 = 2000.0;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_hall_is_the_simulators_world_and_the_head_reading_points_at_the_target() {
        let w = HallWorld::new(3, HallScenario::TargetBlocked, Some(20.0)).unwrap();
        assert!((w.duration_s - 20.0).abs() < 1e-9);
        // Truth at the start is the path's start.
        assert_eq!(w.truth(0.0), w.recording.truth[0].pose);
        // The head reading that points at the target makes the camera look at it: the target's
        // centre projects to the middle column of the nominal camera (up to the lens as built).
        let t = 12.0;
        let pose = w.camera_pose(t, w.head_reading_deg(t), [0.0; 3]).unwrap();
        let p = w
            .actual_camera
            .project(&pose.to_camera(&w.target.centre_m))
            .unwrap();
        assert!((p[0] - w.actual_camera.cx).abs() < 1.0, "{p:?}");
        // Vision's yaw from that view and reading, with the calibration agvloc is given, is the
        // AGV's yaw up to what the calibration left of the platform's zero.
        let cal = w.calibration().vision;
        let yaw = pose.optical_axis_yaw() - w.head_reading_deg(t).to_radians() - cal.yaw_offset_rad;
        let left = w.agv.hardware.platform_zero_rad - w.agv.belief.vision.yaw_offset_rad;
        assert!((wrap(yaw - w.truth(t)[2]) - left).abs() < 1e-9);
        // The head works at mid-range, far from its limits.
        assert!((90.0..270.0).contains(&w.head_reading_deg(t)));
        // The outage of sim's target-loss scenario: nothing in view.
        assert!(w.camera_pose(14.0, 0.0, [0.0; 3]).is_none());
        assert!(w.blocked(18.9) && !w.blocked(19.0));
        // 10 Hz telegrams and 60 Hz gyro over the 20 s.
        assert_eq!(w.wheels().len(), 200);
        let truth_rate = w.agv.hardware.gyro_bias_radps;
        assert!((w.yaw_rate(1.0) - truth_rate).abs() < 0.01);
        let csv = w.truth_csv(1_000_000_000);
        assert!(csv.starts_with("t_ms,x_mm,y_mm,yaw_deg\n1000.000,"));
        assert_eq!(csv.lines().count(), 2002);
    }

    #[test]
    fn scenario_names_round_trip() {
        for (n, s) in HallScenario::ALL {
            assert_eq!(n.parse::<HallScenario>(), Ok(s));
            assert_eq!(s.to_string(), n);
        }
        assert!("x".parse::<HallScenario>().unwrap_err().contains("nominal"));
    }
}
