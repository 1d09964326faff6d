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
//! - **The long path** (`long-path`, `long-path-blocked`): `sim`'s long path past the seven
//!   targets of [`crate::longpath`] (each with its own designed LED layout,
//!   [`LONG_PATH_LAYOUT_SEEDS`], placed where it really stands; the daemon is given where
//!   `calibrate target` put it). Every camera frame draws every board in view, so a hand-over
//!   often has two in one frame. The daemon's platform node chooses the target and turns the
//!   head; the hall only plays where each head really points, and reports each head's turns
//!   (as the head moved, not as the daemon said) for `scripts/hall-score` to score the
//!   hand-overs. With two cameras ([`HallWorld::new`]'s `cameras`) the back chain has its own
//!   head on its own pseudo-terminal and its own fake GigE Vision camera on its own loopback
//!   address, the chain `sim --cameras 2` draws for the seed
//!   ([`crate::calibration::calibrated_back_chain`]).
//!
//! Times: world time 0 is the hall's start, `t0_ns` on agvloc's clock (`CLOCK_MONOTONIC`);
//! the truth file carries agvloc's clock in ms, as registers 10–11 carry the pose time.

use crate::calibration::{
    calibrated_agv, calibrated_back_chain, hall_target, Agv, Method, Procedure,
};
use crate::sensors::{Reading, Recording, SensorModel, VisionMode};
use crate::sim::{
    hall_recording, kinematic_recording, Pipelines, Scenario, OUTAGE_PATH_S, SETTLE_S,
};
use agvloc_fusion::camera::Camera;
use agvloc_fusion::distinguish::irregular;
use agvloc_fusion::files::CalibrationFile;
use agvloc_fusion::pnp::Pose;
use agvloc_fusion::sr_cdkf::wrap;
use agvloc_fusion::target::{Target as LedTarget, TargetSet};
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
    /// `sim`'s long path past seven targets, handing over between them, every device well.
    LongPath,
    /// The long path with the front camera blocked for 10 s on the straight, then (with two
    /// cameras) the back one (`sim --scenario long-path-blocked`'s windows).
    LongPathBlocked,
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
        ("long-path", LongPath),
        ("long-path-blocked", LongPathBlocked),
    ]
);

impl HallScenario {
    /// Whether it drives the long path past several targets.
    pub fn is_long_path(self) -> bool {
        matches!(self, HallScenario::LongPath | HallScenario::LongPathBlocked)
    }

    /// The simulator's scenario whose path, sensors and blocking it plays.
    pub fn simulated(self) -> Scenario {
        match self {
            HallScenario::LongPath => Scenario::LongPath,
            HallScenario::LongPathBlocked => Scenario::LongPathBlocked,
            _ => Scenario::PaperKinematic,
        }
    }

    /// Its events with `cameras` cameras, world time (s), in order.
    pub fn events(self, cameras: u8) -> Vec<(f64, Happening)> {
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
            HallScenario::LongPath => Vec::new(),
            HallScenario::LongPathBlocked => (0..cameras.min(2))
                .flat_map(|camera| {
                    Scenario::LongPathBlocked
                        .blocked(camera)
                        .into_iter()
                        .flat_map(move |(a, b)| {
                            [
                                (SETTLE_S + a, Happening::CameraBlocked { camera }),
                                (SETTLE_S + b, Happening::CameraVisible { camera }),
                            ]
                        })
                })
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
    /// Nothing is in view of one camera from now on (a trolley in its line of sight).
    CameraBlocked {
        /// The camera (0 front, 1 back).
        camera: u8,
    },
    /// That camera sees again.
    CameraVisible {
        /// The camera.
        camera: u8,
    },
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
            Happening::CameraBlocked { .. } => "camera_blocked",
            Happening::CameraVisible { .. } => "camera_visible",
            Happening::ImuUnplugged => "imu_unplugged",
            Happening::ImuReplugged => "imu_replugged",
            Happening::PlcStopped => "plc_stopped",
            Happening::PlcResumed { .. } => "plc_resumed",
            Happening::CameraStopped => "camera_stopped",
            Happening::CameraStarted => "camera_started",
            Happening::Garbage { .. } => "serial_garbage",
        }
    }

    /// The one camera it concerns, if it concerns one.
    pub fn camera(&self) -> Option<u8> {
        match self {
            Happening::CameraBlocked { camera } | Happening::CameraVisible { camera } => {
                Some(*camera)
            }
            _ => None,
        }
    }
}

/// The head's zero points this far from the AGV's forward axis, degrees: the camera works
/// looking forward, at mid-range of the head's soft limits (0–359.99°), so that the servo never
/// has to cross a limit while it follows the target (an installation rule, docs/commissioning.md).
pub const HEAD_MOUNT_DEG: f64 = 180.0;

/// The back chain's head zero from the AGV's forward axis, degrees: forward, so that its
/// camera, looking back and to the side, works at mid-range of the head's limits too.
pub const BACK_HEAD_MOUNT_DEG: f64 = 0.0;

/// The longest hall, s (4 h): its truth and schedules are computed ahead.
pub const LONGEST_HALL_S: f64 = 14_400.0;

/// Rehearsals up to this long draw the sensors exactly as `sim --vision render` does, s.
pub const LONGEST_RENDERED_S: f64 = 120.0;

/// The PLC's timer against the PC: its value at world time 0, ms, and its drift (relative). An
/// assumption: a free-running PLC timer from a crystal of ±50 ppm.
pub const PLC_CLOCK: (u32, f64) = (1_234_567, 30e-6);

/// The long path's LED layouts: the [`agvloc_fusion::distinguish::irregular`] seed of each of
/// its seven boards, in [`crate::longpath::TARGETS`]' order. They are the layouts
/// `agvloc targets design --count 7 --names L1,L2,L3,L4,L5,L6,L7 --subsets 16` chose (each
/// told apart from those before it by the check of `agvloc targets check`; docs/targets.md):
/// the first seven seeds all passed.
pub const LONG_PATH_LAYOUT_SEEDS: [u64; 7] = [1, 2, 3, 4, 5, 6, 7];

/// One board of the hall.
#[derive(Debug, Clone, PartialEq)]
pub struct Board {
    /// Its id (on `vision/pose`, in the targets file).
    pub id: u16,
    /// Its LEDs where they really are: what the cameras see.
    pub placed: LedTarget,
    /// Where its normal really points, rad.
    pub normal_rad: f64,
    /// Its LEDs where `agvloc calibrate target` put them: what agvloc is told.
    pub believed: LedTarget,
    /// Where agvloc is told its normal points, rad (`facing_deg`).
    pub facing_rad: f64,
}

/// One camera on its platform, as built and as calibrated.
#[derive(Debug, Clone)]
pub struct HallChain {
    /// The chain as built and calibrated (the front chain's is the whole AGV: its wheels and
    /// gyro too).
    pub agv: Agv,
    /// The camera as calibrated in the lab (what agvloc is told).
    pub nominal_camera: Camera,
    /// The camera as built (what renders the frames).
    pub actual_camera: Camera,
    /// Its head's zero from the AGV's forward axis, degrees.
    pub head_mount_deg: f64,
}

impl HallChain {
    fn new(agv: Agv, head_mount_deg: f64) -> Self {
        let nominal_camera = Camera {
            fx: agv.model.focal_px,
            fy: agv.model.focal_px,
            ..Camera::default()
        };
        let actual_camera = agv.hardware.lens_as_built(&nominal_camera);
        Self {
            agv,
            nominal_camera,
            actual_camera,
            head_mount_deg,
        }
    }
}

/// Why the hall's world could not be made.
#[derive(Debug, thiserror::Error)]
pub enum HallWorldError {
    /// The simulated calibration.
    #[error("the simulated calibration failed: {0}")]
    Calibration(#[from] agvloc_fusion::calibration::CalibrationError),
    /// What was asked makes no sense.
    #[error("{0}")]
    Asked(String),
}

/// The simulated hall: the world of one seed and what its sensors report.
#[derive(Debug, Clone)]
pub struct HallWorld {
    /// The scenario.
    pub scenario: HallScenario,
    /// The camera chains: the front one (camera 0), then the back one (camera 1) if there is
    /// one.
    pub chains: Vec<HallChain>,
    /// The sensors' readings along the path (the wheels and the gyro are played from it) and
    /// the truth every millisecond.
    pub recording: Recording,
    /// How long it plays, s.
    pub duration_s: f64,
    /// The hall's boards: the paper's one target, or the long path's seven.
    pub boards: Vec<Board>,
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
    /// The hall of `seed` playing `scenario` for `duration_s` (default: the whole path: the
    /// paper's 60 s, the long path's 198 s) with `cameras` camera chains (2: the long path
    /// only).
    pub fn new(
        seed: u64,
        scenario: HallScenario,
        duration_s: Option<f64>,
        cameras: u8,
    ) -> Result<Self, HallWorldError> {
        if !(1..=2).contains(&cameras) {
            return Err(HallWorldError::Asked(format!(
                "{cameras} cameras: the hall has one or two"
            )));
        }
        if cameras == 2 && !scenario.is_long_path() {
            return Err(HallWorldError::Asked(format!(
                "two cameras need a long-path scenario (the paper's path has one target, in front): not {scenario}"
            )));
        }
        // The AGV of `sim --vision render` for this seed: the same draw and calibration.
        let sim = scenario.simulated();
        let base = sim.model(&SensorModel::default(), seed);
        let render = SensorModel {
            vision: VisionMode::Render,
            ..base
        };
        let mut agv = calibrated_agv(&render, Method::Agvloc, &Procedure::default(), seed)?;
        let back = match cameras {
            2 => Some(calibrated_back_chain(
                &render,
                Method::Agvloc,
                &Procedure::default(),
                seed,
            )?),
            _ => None,
        };
        let path_s = duration_s.map(|d| d - SETTLE_S);
        let (recording, end) = if scenario.is_long_path() {
            // The long path's wheels and gyro as `sim --scenario long-path [--cameras 2]`
            // draws them (its modelled vision is drawn too, and not used).
            hall_recording(sim, &agv, back.as_ref(), path_s)
        } else {
            // The wheels and the gyro exactly as `sim --vision render` draws them for this
            // seed (its vision is rendered live instead, at the head's real pan). A rehearsal
            // longer than `sim`'s (a soak: the path, then standing) draws them with the
            // modelled vision, which skips rendering what is not used: the same models,
            // another noise realisation.
            if duration_s.is_some_and(|d| d > LONGEST_RENDERED_S) {
                agv.model.vision = VisionMode::Model;
            }
            let r = kinematic_recording(sim, &agv, path_s);
            agv.model.vision = VisionMode::Render;
            r
        };
        let boards = if scenario.is_long_path() {
            long_path_boards(seed)?
        } else {
            let t = world_target();
            vec![Board {
                id: 1,
                placed: t.clone(),
                normal_rad: hall_target().normal_rad,
                believed: t,
                facing_rad: hall_target().normal_rad,
            }]
        };
        let gyro = recording
            .events
            .iter()
            .filter_map(|e| match e.reading {
                Reading::YawRate(w) => Some((e.t_ns as f64 * 1e-9, w)),
                _ => None,
            })
            .collect();
        let mut chains = vec![HallChain::new(agv, HEAD_MOUNT_DEG)];
        chains.extend(back.map(|b| HallChain::new(b, BACK_HEAD_MOUNT_DEG)));
        Ok(Self {
            scenario,
            events: scenario
                .events(cameras)
                .into_iter()
                .filter(|(t, _)| *t < end)
                .collect(),
            boards,
            chains,
            recording,
            duration_s: end,
            gyro,
        })
    }

    /// The AGV (its front chain, wheels and gyro).
    pub fn agv(&self) -> &Agv {
        &self.front().agv
    }

    /// The front chain.
    pub fn front(&self) -> &HallChain {
        // `new` always makes the front chain.
        &self.chains[0]
    }

    /// How many cameras.
    pub fn cameras(&self) -> u8 {
        self.chains.len() as u8
    }

    fn chain(&self, camera: u8) -> &HallChain {
        self.chains.get(usize::from(camera)).unwrap_or(self.front())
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

    /// Whether camera `camera` sees nothing at world time `t_s` (the target blocked, or that
    /// camera's line of sight).
    pub fn blocked(&self, camera: u8, t_s: f64) -> bool {
        let mut blocked = false;
        for (t, h) in &self.events {
            if *t > t_s {
                break;
            }
            match h {
                Happening::TargetBlocked => blocked = true,
                Happening::TargetVisible => blocked = false,
                Happening::CameraBlocked { camera: c } if *c == camera => blocked = true,
                Happening::CameraVisible { camera: c } if *c == camera => blocked = false,
                _ => {}
            }
        }
        blocked
    }

    /// Camera `camera`'s rotation centre in the world at world time `t_s`, and the AGV's yaw.
    fn rotation_centre(&self, camera: u8, t_s: f64) -> (Vector2<f64>, f64) {
        let pose = self.truth(t_s);
        let rc = self
            .chain(camera)
            .agv
            .hardware
            .mounting
            .to_rotation_centre(&pose);
        (Vector2::new(rc[0], rc[1]), pose[2])
    }

    /// Camera `camera`'s platform's true angle from the AGV's axis towards board `board`'s
    /// centre at world time `t_s`, rad (where a perfect servo would point).
    pub fn bearing_to(&self, camera: u8, board: usize, t_s: f64) -> f64 {
        let (rc, yaw) = self.rotation_centre(camera, t_s);
        let c = self
            .boards
            .get(board)
            .map_or(rc, |b| b.placed.centre_m.xy());
        wrap((c[1] - rc[1]).atan2(c[0] - rc[0]) - yaw)
    }

    /// What camera `camera`'s head reports when it points at board `board` at world time
    /// `t_s`, degrees in [0, 360) (its reading is the true angle less the platform's zero as
    /// mounted and less its head's mounting, [`HEAD_MOUNT_DEG`] or [`BACK_HEAD_MOUNT_DEG`]).
    pub fn head_reading_deg(&self, camera: u8, board: usize, t_s: f64) -> f64 {
        let chain = self.chain(camera);
        (self.bearing_to(camera, board, t_s) - chain.agv.hardware.platform_zero_rad)
            .to_degrees()
            .sub(chain.head_mount_deg)
            .rem_euclid(360.0)
    }

    /// The board camera `camera` should look at when the hall starts: the one the platform
    /// node's hand-over rule chooses from the standing AGV ([`agvloc_fusion::handover::choose`]),
    /// where the last run left its head.
    pub fn first_board(&self, camera: u8) -> usize {
        use agvloc_fusion::handover::{camera_path, choose, Placement};
        let chain = self.chain(camera);
        let config = crate::sim::handover_config(&chain.agv.model);
        let placements: Vec<Placement> = self
            .boards
            .iter()
            .map(|b| Placement {
                id: b.id,
                centre_m: b.believed.centre_m.xy(),
                normal_rad: b.facing_rad,
            })
            .collect();
        let body = chain.agv.belief.mounting.rotation_centre_body_m;
        let path = camera_path(&config, &self.truth(0.0), &Default::default(), &body);
        choose(&config, &placements, None, &path)
            .and_then(|id| self.boards.iter().position(|b| b.id == id))
            .unwrap_or(0)
    }

    /// The yaw of camera `camera`'s optical axis with its head reading `head_deg`, rad.
    fn axis_yaw(&self, camera: u8, t_s: f64, head_deg: f64) -> f64 {
        let chain = self.chain(camera);
        // Added in the order the one-camera hall always added them (bit for bit the same).
        let platform =
            (head_deg + chain.head_mount_deg).to_radians() + chain.agv.hardware.platform_zero_rad;
        self.truth(t_s)[2] + platform
    }

    /// The board nearest camera `camera`'s optical axis with its head reading `head_deg`, and
    /// how far off the axis it is, rad.
    fn nearest_board(&self, camera: u8, t_s: f64, head_deg: f64) -> Option<(usize, f64)> {
        let (rc, _) = self.rotation_centre(camera, t_s);
        let axis = self.axis_yaw(camera, t_s, head_deg);
        self.boards
            .iter()
            .enumerate()
            .map(|(k, b)| {
                let to = b.placed.centre_m.xy() - rc;
                (k, wrap(to[1].atan2(to[0]) - axis).abs())
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }

    /// The board camera `camera` looks at with its head reading `head_deg` at world time
    /// `t_s`: the one nearest its optical axis, if that one is within the lens's half field of
    /// view (none while it is blocked).
    pub fn looked_at(&self, camera: u8, t_s: f64, head_deg: f64) -> Option<u16> {
        if self.blocked(camera, t_s) {
            return None;
        }
        self.in_sight(camera, t_s, head_deg)
    }

    /// The board camera `camera` points at with its head reading `head_deg` at world time
    /// `t_s`, blocked or not: the one nearest its optical axis within the whole sensor's half
    /// field of view (the follow window, following the board, may hold less).
    pub fn in_sight(&self, camera: u8, t_s: f64, head_deg: f64) -> Option<u16> {
        let lens = self.chain(camera).actual_camera;
        let half_fov = (lens.cx.max(f64::from(lens.width) - lens.cx) / lens.fx).atan();
        self.nearest_board(camera, t_s, head_deg)
            .filter(|(_, off)| *off <= half_fov)
            .and_then(|(k, _)| self.boards.get(k))
            .map(|b| b.id)
    }

    /// Camera `camera`'s pose at world time `t_s` with its head reading `head_deg`, shaken by
    /// the vibration `vib` (three unit Gauss–Markov values: along, across the line of sight,
    /// yaw; their size is the sensor model's at the distance and view angle of the board it
    /// looks at), or `None` while it sees nothing.
    pub fn camera_pose(&self, camera: u8, t_s: f64, head_deg: f64, vib: [f64; 3]) -> Option<Pose> {
        if self.blocked(camera, t_s) {
            return None;
        }
        let chain = self.chain(camera);
        let model = &chain.agv.model;
        let (rc, _) = self.rotation_centre(camera, t_s);
        let board = self
            .nearest_board(camera, t_s, head_deg)
            .and_then(|(k, _)| self.boards.get(k))?;
        let los = rc - board.placed.centre_m.xy();
        let d = los.norm().max(0.1);
        let bearing = los[1].atan2(los[0]);
        let alpha = wrap(bearing - board.normal_rad);
        let (major, minor, yaw_sd) = model.vision_sd(d, alpha);
        // The vibration part of the vision model (`sensors`' render mode moves the camera by it).
        let c = (1.0 - model.vision_white_fraction).sqrt();
        let u = los / d;
        let u_perp = Vector2::new(-u[1], u[0]);
        let shake = u * (major * c * vib[0]) + u_perp * (minor * c * vib[1]);
        let centre = Vector3::new(rc[0] + shake[0], rc[1] + shake[1], 0.0);
        let yaw = self.axis_yaw(camera, t_s, head_deg) + yaw_sd * c * vib[2];
        Some(Pose::looking(centre, yaw, 0.0, 0.0))
    }

    /// What agvloc is told of camera `camera`'s chain: its calibration file (the vision's
    /// corrections and the rotation centre on the AGV, as `calibrate` writes them).
    pub fn calibration(&self, camera: u8) -> CalibrationFile {
        let chain = self.chain(camera);
        let mut vision = chain.agv.belief.vision;
        // The yaw offset the calibration measures includes the head's mounting.
        vision.yaw_offset_rad = wrap(vision.yaw_offset_rad + chain.head_mount_deg.to_radians());
        CalibrationFile {
            vision,
            rotation_centre_body_m: Some(chain.agv.belief.mounting.rotation_centre_body_m),
        }
    }

    /// The fusion settings an integrator runs camera `camera`'s chain with (its measured
    /// vibration), as `sim` runs agvloc.
    pub fn pipelines(&self, camera: u8) -> Pipelines {
        Pipelines::for_agv(&self.chain(camera).agv)
    }

    /// The targets as agvloc is told them: every board where `calibrate target` put it, with
    /// its facing (for the hand-over).
    pub fn target_set(&self) -> Result<TargetSet, agvloc_fusion::target::TargetSetError> {
        let mut set = TargetSet::new(
            self.boards
                .iter()
                .map(|b| (u32::from(b.id), b.believed.clone()))
                .collect(),
        )?;
        for b in &self.boards {
            set.set_facing(u32::from(b.id), b.facing_rad)?;
        }
        Ok(set)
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

/// The long path's boards for `seed`: each of [`crate::longpath::hall`]'s targets with its
/// designed layout ([`LONG_PATH_LAYOUT_SEEDS`]), its LEDs where it stands and where its
/// calibration put it.
fn long_path_boards(seed: u64) -> Result<Vec<Board>, HallWorldError> {
    crate::longpath::hall(seed)
        .iter()
        .zip(LONG_PATH_LAYOUT_SEEDS)
        .map(|(t, layout_seed)| {
            let name = format!("L{}", t.id);
            let layout = irregular(&name, layout_seed, Vector3::zeros());
            let at = |p: &crate::sensors::Target| {
                layout
                    .placed(
                        &name,
                        p.normal_rad,
                        Vector3::new(p.centre_m[0], p.centre_m[1], 0.0),
                    )
                    .map_err(|e| HallWorldError::Asked(format!("board {name}: {e}")))
            };
            Ok(Board {
                id: t.id,
                placed: at(&t.placed)?,
                normal_rad: t.placed.normal_rad,
                believed: at(&t.believed)?,
                facing_rad: t.believed.normal_rad,
            })
        })
        .collect()
}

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

/// What a file [`HallWorld::config_files`] writes holds, for its writer's check.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConfigFile {
    /// The run file, `agvloc.toml`.
    Run,
    /// A `camera.toml`.
    Camera,
    /// A `target.toml`.
    Target,
    /// A `targets.toml`.
    Targets,
    /// A `calibration.toml`.
    Calibration,
    /// The wheels' geometry.
    Geometry,
}

impl HallWorld {
    /// The `agvloc.toml` that points `agvloc run` at the hall's devices, and the files it
    /// names (relative to it): each camera as calibrated in the lab (`hall-camera.toml`,
    /// `hall-camera-back.toml`), the target as placed (`hall-target.toml`) or the long path's
    /// boards as `calibrate target` placed them (`hall-targets.toml`), each chain's calibration
    /// (`hall-calibration.toml`, `hall-calibration-back.toml`), the wheels (`hall-agv.toml`);
    /// the fusion configured as `sim` runs it (each chain's vibration as measured at
    /// standstill, 60 Hz); on the long path the platforms hand over between the boards.
    pub fn config_files(
        &self,
        hall: &HallSetup,
        daemon: &DaemonSetup,
    ) -> Result<Vec<(String, ConfigFile, String)>, HallWorldError> {
        let long = self.scenario.is_long_path();
        let handover = if long {
            "handover = true              # chooses among hall-targets.toml's boards from the pose\n"
        } else {
            ""
        };
        let target_file = if long {
            "hall-targets.toml"
        } else {
            "hall-target.toml"
        };
        let camera = |section: &str, address: &Option<String>| {
            match address {
            Some(a) => format!(
                "[{section}]\n\
                 device = {a:?}               # the mock GigE Vision camera (production: its id or address)\n\
                 pixel_format = \"Mono8\"\n\
                 exposure_us = {EXPOSURE_US}\n\
                 gain_db = 0\n\
                 frame_rate_hz = {}\n\
                 follow_window = [{}, {}]     # a sensor window around the target keeps the rate up\n\n",
                hall.camera_rate_hz, FOLLOW_WINDOW_PX[0], FOLLOW_WINDOW_PX[1]
            ),
            None => String::new(),
        }
        };
        let vibration = |camera: u8| {
            let p = self.pipelines(camera);
            let (mm, deg) = p.agvloc_vision_vibration;
            let at_m = p.agvloc_vision_vibration_at_m;
            let c = p.agvloc_vision_correlation;
            format!(
                "# As `agvloc calibrate vibration{}` measured them on this AGV at standstill,\n\
                 # {at_m} m from the target.\n\
                 vision_vibration_mm = {mm}\n\
                 vision_vibration_deg = {deg}\n\
                 vision_vibration_at_m = {at_m}\n\
                 vision_correlation = [{}, {}]\n",
                if camera == 1 { " --camera 1" } else { "" },
                c.share,
                c.tau_s
            )
        };
        let blackbox = match &daemon.blackbox {
            Some(d) => format!(
                "\n[blackbox]\ndir = {:?}\nmax_total_mib = 2048\nframe_every = 5\n",
                d.display().to_string()
            ),
            None => String::new(),
        };
        let back = match (&hall.back, self.chains.get(1)) {
            (Some(b), Some(_)) => format!(
                "\n# The back camera chain (docs/targets.md, \"The back camera in the daemon\").\n\
                 [back.platform]\n\
                 port = {:?}\n\
                 track = true\n\
                 {handover}\n\
                 {}\
                 [back.vision]\n\
                 camera = \"hall-camera-back.toml\"\n\
                 target = \"{target_file}\"\n\
                 calibration = \"hall-calibration-back.toml\"\n\
                 platform_step_deg = 0.01\n\n\
                 [fusion.back]\n\
                 calibration = \"hall-calibration-back.toml\"\n\
                 {}",
                b.platform_link.display().to_string(),
                camera("back.camera", &b.camera_address),
                vibration(1),
            ),
            (None, None) => String::new(),
            _ => {
                return Err(HallWorldError::Asked(
                    "the hall's setup and its world disagree on the back camera".into(),
                ))
            }
        };
        let run = format!(
            "# Written by `agvloc mock hall --seed {seed} --scenario {scenario}{cameras}`: `agvloc run`\n\
             # on the simulated hall's devices (docs/commissioning.md).\n\
             domain = {domain:?}\n\n\
             [platform]\n\
             port = {platform:?}\n\
             track = true                 # the servo keeps the target centred; the head really turns\n\
             {handover}\n\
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
             target = \"{target_file}\"\n\
             calibration = \"hall-calibration.toml\"\n\
             platform_step_deg = 0.01\n\n\
             [fusion]\n\
             rate_hz = 60\n\
             calibration = \"hall-calibration.toml\"\n\
             {vibration}\n\
             [gateway]\n\
             bind = \"{gateway}\"\n\
             calibrated = true\n\
             {back}{blackbox}",
            seed = self.agv().seed,
            scenario = self.scenario,
            cameras = if self.cameras() == 2 { " --cameras 2" } else { "" },
            domain = daemon.domain,
            platform = hall.platform_link.display().to_string(),
            imu = hall.imu_link.display().to_string(),
            plc = hall.plc_to,
            camera = camera("camera", &hall.camera_address),
            vibration = vibration(0),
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
        use agvloc_fusion::files::{calibration_toml, camera_toml, target_toml, targets_toml};
        let mut files = vec![
            ("agvloc.toml".to_owned(), ConfigFile::Run, run),
            (
                "hall-camera.toml".into(),
                ConfigFile::Camera,
                camera_toml(&self.front().nominal_camera),
            ),
        ];
        if long {
            let set = self
                .target_set()
                .map_err(|e| HallWorldError::Asked(format!("the hall's targets: {e}")))?;
            files.push((target_file.into(), ConfigFile::Targets, targets_toml(&set)));
        } else {
            let t = &self
                .boards
                .first()
                .map(|b| b.believed.clone())
                .unwrap_or_default();
            files.push((target_file.into(), ConfigFile::Target, target_toml(t)));
        }
        files.push((
            "hall-calibration.toml".into(),
            ConfigFile::Calibration,
            calibration_toml(&self.calibration(0)),
        ));
        if let Some(b) = self.chains.get(1) {
            files.push((
                "hall-camera-back.toml".into(),
                ConfigFile::Camera,
                camera_toml(&b.nominal_camera),
            ));
            files.push((
                "hall-calibration-back.toml".into(),
                ConfigFile::Calibration,
                calibration_toml(&self.calibration(1)),
            ));
        }
        files.push(("hall-agv.toml".into(), ConfigFile::Geometry, wheels));
        Ok(files)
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
    /// The cameras' frame rate at start, Hz.
    pub camera_rate_hz: f64,
    /// The back chain's devices (a world of two cameras needs them).
    pub back: Option<ChainSetup>,
}

/// Where the played hall puts the back chain's devices.
#[derive(Debug, Clone, PartialEq)]
pub struct ChainSetup {
    /// Its head's stable path.
    pub platform_link: std::path::PathBuf,
    /// Its camera's GigE Vision address (another than the front one's).
    pub camera_address: Option<String>,
    /// Its camera's serial number.
    pub camera_serial: String,
}

impl HallSetup {
    fn platform_link(&self, camera: u8) -> Option<&std::path::Path> {
        match camera {
            0 => Some(&self.platform_link),
            _ => self.back.as_ref().map(|b| b.platform_link.as_path()),
        }
    }

    fn camera(&self, camera: u8) -> Option<(String, String)> {
        match camera {
            0 => self
                .camera_address
                .clone()
                .map(|a| (a, self.camera_serial.clone())),
            _ => self.back.as_ref().and_then(|b| {
                b.camera_address
                    .clone()
                    .map(|a| (a, b.camera_serial.clone()))
            }),
        }
    }
}

/// One turn of a head, as the head moved (faster than [`TURN_DPS`]), whoever sent it: a
/// hand-over, or a re-aim at the same board (the servo's search sweep, 9.5°/s on the mock
/// head, is slower and not reported).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Turn {
    /// The camera (0 front, 1 back).
    pub camera: u8,
    /// When it started and ended, world time, s.
    pub from_s: f64,
    /// See `from_s`.
    pub to_s: f64,
    /// The head's reading before and after, degrees.
    pub from_deg: f64,
    /// See `from_deg`.
    pub to_deg: f64,
    /// The board the camera looked at before and after ([`HallWorld::looked_at`]).
    pub from_target: Option<u16>,
    /// See `from_target`.
    pub to_target: Option<u16>,
}

/// A head turning faster than this is turning to another target, °/s: the servo follows a
/// target at the AGV's yaw rate plus the bearing's (at most about 6°/s on the long path: 2.6°/s
/// of bearing passing a board 6.5 m away at 0.3 m/s, 3.4°/s of yaw round the nose), its search
/// sweeps at 9.5°/s, a hand-over turns at the head's goto speed (30°/s).
pub const TURN_DPS: f64 = 12.0;

/// A turn smaller than this is not reported, degrees.
const TURN_MIN_DEG: f64 = 5.0;

/// Watches one head's pan for [`Turn`]s.
#[derive(Debug, Clone, Default)]
struct TurnWatch {
    /// The last sample: world time s, pan degrees.
    last: Option<(f64, f64)>,
    /// The turn under way: its start (s, degrees).
    turning: Option<(f64, f64)>,
}

impl TurnWatch {
    /// Takes a sample; returns a turn that has just ended (start s, start deg, end s, end deg).
    fn sample(&mut self, t_s: f64, pan_deg: f64) -> Option<(f64, f64, f64, f64)> {
        let last = self.last.replace((t_s, pan_deg));
        let (t0, p0) = last?;
        let dt = t_s - t0;
        if dt <= 0.0 {
            return None;
        }
        let rate = ((pan_deg - p0 + 180.0).rem_euclid(360.0) - 180.0).abs() / dt;
        match (self.turning, rate > TURN_DPS) {
            (None, true) => {
                self.turning = Some((t0, p0));
                None
            }
            (Some((ts, ps)), false) => {
                self.turning = None;
                let swing = ((p0 - ps + 180.0).rem_euclid(360.0) - 180.0).abs();
                (swing >= TURN_MIN_DEG).then_some((ts, ps, t0, p0))
            }
            _ => None,
        }
    }
}

/// What happened while the hall played.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HallSummary {
    /// Telegrams sent.
    pub telegrams: u64,
    /// The front camera's frames served.
    pub frames: u64,
    /// The back camera's frames served (two cameras).
    pub back_frames: Option<u64>,
    /// The events as they happened: world time (s), agvloc's clock (ns), what.
    pub events: Vec<(f64, u64, Happening)>,
    /// The heads' turns, in order of their end.
    pub turns: Vec<Turn>,
    /// World time played, s.
    pub played_s: f64,
    /// How long the front camera took to draw a frame after stamping it, µs: fastest and
    /// median (the mock's readout latency; `None` without a camera).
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
    /// The setup does not fit the world.
    #[error("hall: {0}")]
    Setup(String),
}

/// The hall playing: every device live, the clock running.
pub struct HallRun {
    world: std::sync::Arc<HallWorld>,
    setup: HallSetup,
    t0: std::time::Instant,
    t0_ns: u64,
    /// Each chain's head.
    heads: Vec<crate::serial_device::DeviceThread<crate::platform::SimHead>>,
    imu: crate::serial_device::DeviceThread<crate::imu::SimImu>,
    /// Each chain's camera, while it streams.
    #[cfg(feature = "aravis")]
    cameras: Vec<Option<crate::gv_camera::MockGvCamera>>,
    /// Each chain's frames before its camera last started.
    frames_before: Vec<u64>,
    /// Each chain's mount vibration.
    #[cfg_attr(not(feature = "aravis"), allow(dead_code))]
    vibration: Vec<std::sync::Arc<std::sync::Mutex<Vibration>>>,
    turns: Vec<TurnWatch>,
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
        if setup.back.is_some() != (world.cameras() == 2) {
            return Err(HallError::Setup(format!(
                "a world of {} camera(s) and a setup {} a back chain",
                world.cameras(),
                if setup.back.is_some() {
                    "with"
                } else {
                    "without"
                }
            )));
        }
        let world = std::sync::Arc::new(world);
        let t0 = std::time::Instant::now();
        let t0_ns = mono_ns();
        let mut heads = Vec::new();
        for camera in 0..world.cameras() {
            let mut head = crate::platform::SimHead::new(crate::platform::HeadConfig::default());
            // The head parked pointing at its first target (where the last run left it).
            let board = world.first_board(camera);
            head.set_pan_deg(world.head_reading_deg(camera, board, 0.0));
            let link = setup
                .platform_link(camera)
                .ok_or_else(|| HallError::Setup(format!("no head path for camera {camera}")))?;
            heads.push(DeviceThread::spawn(head, link)?);
        }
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
        let seed = world.agv().seed;
        let vibration = world
            .chains
            .iter()
            .enumerate()
            .map(|(k, c)| {
                // The front chain's stream as before; the back one's of its own.
                let s = seed ^ (k as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
                std::sync::Arc::new(std::sync::Mutex::new(Vibration::new(
                    s,
                    c.agv.model.vibration_tau_s,
                )))
            })
            .collect();
        let n = world.chains.len();
        let mut run = Self {
            wheels: world.wheels(),
            vibration,
            world,
            setup,
            t0,
            t0_ns,
            heads,
            imu,
            #[cfg(feature = "aravis")]
            cameras: (0..n).map(|_| None).collect(),
            frames_before: vec![0; n],
            turns: vec![TurnWatch::default(); n],
            socket,
            next_wheel: 0,
            seq: 0,
            plc_stopped: false,
            next_event: 0,
            garbage: rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x6761_7262),
            summary: HallSummary::default(),
        };
        for camera in 0..run.world.cameras() {
            run.start_camera(camera)?;
        }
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

    /// Camera `camera`'s head's pseudo-terminal path.
    pub fn platform_path(&self, camera: u8) -> Option<&std::path::Path> {
        self.heads.get(usize::from(camera)).map(|h| h.path())
    }

    /// The IMU's pseudo-terminal path.
    pub fn imu_path(&self) -> &std::path::Path {
        self.imu.path()
    }

    /// Camera `camera`'s head's pan now, degrees.
    pub fn head_deg(&self, camera: u8) -> Option<f64> {
        self.heads.get(usize::from(camera))?.with(|h| h.pan_deg())
    }

    #[cfg(feature = "aravis")]
    fn start_camera(&mut self, camera: u8) -> Result<(), HallError> {
        use crate::gv_camera::{FrameTime, MockCameraConfig, MockGvCamera};
        let Some((address, serial)) = self.setup.camera(camera) else {
            return Ok(());
        };
        let k = usize::from(camera);
        let (Some(head), Some(vibration)) = (self.heads.get(k), self.vibration.get(k)) else {
            return Ok(());
        };
        let world = self.world.clone();
        let head = head.shared();
        let vibration = vibration.clone();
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
            world.camera_pose(camera, t_s, pan, vib)
        };
        let w = &self.world;
        let mut boards = w.boards.iter().map(|b| b.placed.clone());
        let target = boards.next().unwrap_or_default();
        let mock = MockGvCamera::start(MockCameraConfig {
            address,
            serial,
            camera: w.chain(camera).actual_camera,
            target,
            more_targets: boards.collect(),
            views: Vec::new(),
            frames_per_view: 1,
            source: Some(Box::new(source)),
            render: crate::render::RenderConfig {
                seed: w
                    .agv()
                    .seed
                    .wrapping_mul(1_000_003)
                    .wrapping_add(u64::from(camera)),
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
        if let Some(c) = self.cameras.get_mut(k) {
            *c = Some(mock);
        }
        Ok(())
    }

    #[cfg(not(feature = "aravis"))]
    fn start_camera(&mut self, camera: u8) -> Result<(), HallError> {
        match self.setup.camera(camera) {
            None => Ok(()),
            Some(_) => Err(HallError::Camera(
                "the camera needs the mock GigE Vision camera (feature aravis)".into(),
            )),
        }
    }

    fn stop_camera(&mut self, camera: u8) {
        #[cfg(feature = "aravis")]
        if let Some(c) = self
            .cameras
            .get_mut(usize::from(camera))
            .and_then(Option::take)
        {
            if let Some(f) = self.frames_before.get_mut(usize::from(camera)) {
                *f += c.frames();
            }
        }
        #[cfg(not(feature = "aravis"))]
        let _ = camera;
    }

    fn frames(&self, camera: u8) -> u64 {
        let k = usize::from(camera);
        #[cfg(feature = "aravis")]
        let now = self
            .cameras
            .get(k)
            .and_then(Option::as_ref)
            .map_or(0, |c| c.frames());
        #[cfg(not(feature = "aravis"))]
        let now = 0;
        self.frames_before.get(k).copied().unwrap_or(0) + now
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
            // The cameras' sources read the world's blocking by time.
            Happening::TargetBlocked
            | Happening::TargetVisible
            | Happening::CameraBlocked { .. }
            | Happening::CameraVisible { .. } => {}
            Happening::ImuUnplugged => self.imu.unplug(),
            Happening::ImuReplugged => self.imu.replug(),
            Happening::PlcStopped => self.plc_stopped = true,
            Happening::PlcResumed { seq_jump } => {
                self.plc_stopped = false;
                self.seq = self.seq.wrapping_add(seq_jump);
            }
            Happening::CameraStopped => self.stop_camera(0),
            Happening::CameraStarted => self.start_camera(0)?,
            Happening::Garbage { bytes } => {
                use rand_chacha::rand_core::Rng;
                for line in 0..2 {
                    let mut b = vec![0u8; bytes];
                    self.garbage.fill_bytes(&mut b);
                    if line == 0 {
                        self.imu.inject(b);
                    } else if let Some(h) = self.heads.first() {
                        h.inject(b);
                    }
                }
            }
        }
        Ok(())
    }

    /// Samples every head for its turns.
    fn watch_heads(&mut self, now_s: f64) {
        for (k, head) in self.heads.iter().enumerate() {
            // The clock read under the head's lock: never behind what another thread read.
            let Some(pan) = head.with(|h| h.pan_deg_at(std::time::Instant::now())) else {
                continue;
            };
            let Some(watch) = self.turns.get_mut(k) else {
                continue;
            };
            if let Some((ts, ps, te, pe)) = watch.sample(now_s, pan) {
                let camera = k as u8;
                self.summary.turns.push(Turn {
                    camera,
                    from_s: ts,
                    to_s: te,
                    from_deg: ps,
                    to_deg: pe,
                    from_target: self.world.in_sight(camera, ts, ps),
                    to_target: self.world.in_sight(camera, te, pe),
                });
            }
        }
    }

    /// Does what is due by now; returns how long until the next thing is due (`None`: the
    /// hall has played to its end).
    pub fn step(&mut self) -> Result<Option<std::time::Duration>, HallError> {
        let now = self.now_s();
        if now >= self.world.duration_s {
            return Ok(None);
        }
        self.watch_heads(now);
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
        // At most 50 ms: the heads are watched at least at 20 Hz.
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
        let fill_us = self
            .cameras
            .first()
            .and_then(Option::as_ref)
            .and_then(|c| c.fill_us());
        #[cfg(not(feature = "aravis"))]
        let fill_us = None;
        HallSummary {
            fill_us,
            frames: self.frames(0),
            back_frames: (self.world.cameras() == 2).then(|| self.frames(1)),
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
        let w = HallWorld::new(3, HallScenario::TargetBlocked, Some(20.0), 1).unwrap();
        assert!((w.duration_s - 20.0).abs() < 1e-9);
        // Truth at the start is the path's start.
        assert_eq!(w.truth(0.0), w.recording.truth[0].pose);
        // The head reading that points at the target makes the camera look at it: the target's
        // centre projects to the middle column of the nominal camera (up to the lens as built).
        let t = 12.0;
        let reading = w.head_reading_deg(0, 0, t);
        let pose = w.camera_pose(0, t, reading, [0.0; 3]).unwrap();
        let lens = w.front().actual_camera;
        let centre = w.boards[0].placed.centre_m;
        let p = lens.project(&pose.to_camera(&centre)).unwrap();
        assert!((p[0] - lens.cx).abs() < 1.0, "{p:?}");
        assert_eq!(w.looked_at(0, t, reading), Some(1));
        assert_eq!(w.looked_at(0, t, reading + 90.0), None);
        // Vision's yaw from that view and reading, with the calibration agvloc is given, is the
        // AGV's yaw up to what the calibration left of the platform's zero.
        let cal = w.calibration(0).vision;
        let yaw = pose.optical_axis_yaw() - reading.to_radians() - cal.yaw_offset_rad;
        let agv = w.agv();
        let left = agv.hardware.platform_zero_rad - agv.belief.vision.yaw_offset_rad;
        assert!((wrap(yaw - w.truth(t)[2]) - left).abs() < 1e-9);
        // The head works at mid-range, far from its limits.
        assert!((90.0..270.0).contains(&reading));
        // The outage of sim's target-loss scenario: nothing in view.
        assert!(w.camera_pose(0, 14.0, 0.0, [0.0; 3]).is_none());
        assert!(w.blocked(0, 18.9) && !w.blocked(0, 19.0));
        // 10 Hz telegrams and 60 Hz gyro over the 20 s.
        assert_eq!(w.wheels().len(), 200);
        let truth_rate = agv.hardware.gyro_bias_radps;
        assert!((w.yaw_rate(1.0) - truth_rate).abs() < 0.01);
        let csv = w.truth_csv(1_000_000_000);
        assert!(csv.starts_with("t_ms,x_mm,y_mm,yaw_deg\n1000.000,"));
        assert_eq!(csv.lines().count(), 2002);
        // The paper's path has one target, in front: no back camera.
        assert!(HallWorld::new(3, HallScenario::Nominal, Some(20.0), 2).is_err());
    }

    #[test]
    fn the_long_path_hall_has_seven_boards_and_each_camera_its_own_chain_and_head() {
        let w = HallWorld::new(3, HallScenario::LongPathBlocked, Some(140.0), 2).unwrap();
        assert_eq!(w.cameras(), 2);
        assert_eq!(w.boards.len(), 7);
        // The boards stand where the long path puts them (their LEDs' centroid a few cm off
        // the board's centre: the layout's own); agvloc is told where the tracker put them:
        // micrometres off, never exact.
        for (b, t) in w.boards.iter().zip(crate::longpath::hall(3)) {
            assert_eq!(b.id, t.id);
            let off = (b.placed.centre_m.xy() - t.placed.centre_m).norm();
            assert!(off < 0.1, "board {} {off}", b.id);
            assert!((b.normal_rad - t.placed.normal_rad).abs() < 1e-12);
            let told = (b.believed.centre_m - b.placed.centre_m).norm();
            assert!(told > 0.0 && told < 2e-4, "board {} {told}", b.id);
        }
        // Each board has its own layout: no two alike.
        for (i, a) in w.boards.iter().enumerate() {
            for b in &w.boards[i + 1..] {
                let shape = |t: &LedTarget| -> Vec<f64> {
                    t.leds
                        .iter()
                        .map(|l| (l.position_m - t.centre_m).norm())
                        .collect()
                };
                assert_ne!(shape(&a.placed), shape(&b.placed));
            }
        }
        // Two chains: the back one is the one `sim --cameras 2` draws, mounted behind.
        let back = &w.chains[1];
        assert!(back.agv.hardware.mounting.rotation_centre_body_m[0] < -2.0);
        assert!(w.front().agv.hardware.mounting.rotation_centre_body_m[0] > 2.0);
        // At the start each head points at a board its camera sees, at mid-range of its
        // limits, and the camera's view of it is that board centred.
        for camera in 0..2 {
            let board = w.first_board(camera);
            let reading = w.head_reading_deg(camera, board, 0.0);
            assert!(
                (45.0..315.0).contains(&reading),
                "camera {camera}: {reading}"
            );
            assert_eq!(w.looked_at(camera, 0.0, reading), Some(w.boards[board].id));
            let pose = w.camera_pose(camera, 0.0, reading, [0.0; 3]).unwrap();
            let lens = w.chains[usize::from(camera)].actual_camera;
            let p = lens
                .project(&pose.to_camera(&w.boards[board].placed.centre_m))
                .unwrap();
            assert!((p[0] - lens.cx).abs() < 1.0, "camera {camera}: {p:?}");
        }
        // The blocked windows: each camera's own, 10 s each, path time 60 and 120 s.
        assert!(w.blocked(0, 70.0) && !w.blocked(1, 70.0));
        assert!(w.blocked(1, 130.0) && !w.blocked(0, 130.0));
        assert!(!w.blocked(0, 64.9) && !w.blocked(0, 75.0));
        // With one camera only the front one is blocked.
        let one = HallWorld::new(3, HallScenario::LongPathBlocked, Some(140.0), 1).unwrap();
        assert_eq!(one.events.len(), 2);
        assert_eq!(
            one.events[0],
            (65.0, Happening::CameraBlocked { camera: 0 })
        );
        // What agvloc is told: the boards with their facing, every id once.
        let set = w.target_set().unwrap();
        assert_eq!(set.len(), 7);
        assert!(wrap(set.facing(6).unwrap() - std::f64::consts::PI).abs() < 1e-3);
        // The back calibration's yaw offset includes its head's mounting (0°), the front's 180°.
        let (f, b) = (w.calibration(0).vision, w.calibration(1).vision);
        assert!(
            wrap(f.yaw_offset_rad - std::f64::consts::PI).abs() < 0.05,
            "{f:?}"
        );
        assert!(b.yaw_offset_rad.abs() < 0.05, "{b:?}");
    }

    #[test]
    fn a_head_turn_is_seen_in_its_pan_and_the_servos_following_is_not() {
        let mut w = TurnWatch::default();
        let mut turns = Vec::new();
        // Following at 4°/s for 10 s, then a 60° turn at 30°/s, then following again.
        let mut pan = 100.0;
        for k in 0..400 {
            let t = f64::from(k) * 0.05;
            pan += if (10.0..12.0).contains(&t) { 1.5 } else { 0.2 };
            turns.extend(w.sample(t, pan));
        }
        assert_eq!(turns.len(), 1, "{turns:?}");
        let (ts, ps, te, pe) = turns[0];
        assert!(
            (ts - 9.95).abs() < 0.06 && (te - 11.95).abs() < 0.06,
            "{turns:?}"
        );
        assert!(((pe - ps) - 60.0).abs() < 1.0, "{turns:?}");
        // Across 0°/360° (the readings wrap), sampled unevenly: one turn of 40°, and a
        // reading that jumps from 359.9° to 0.1° is no turn at all.
        let mut w = TurnWatch::default();
        let mut turns = Vec::new();
        let mut t = 0.0;
        let mut pan: f64 = 350.0;
        for k in 0..200 {
            t += if k % 3 == 0 { 0.02 } else { 0.045 };
            pan = (pan + if (2.0..3.3).contains(&t) { 1.0 } else { 0.05 }).rem_euclid(360.0);
            turns.extend(w.sample(t, pan));
        }
        assert_eq!(turns.len(), 1, "{turns:?}");
        let (_, ps, _, pe) = turns[0];
        let swing = (pe - ps + 180.0).rem_euclid(360.0) - 180.0;
        assert!(swing > 20.0 && pe < 180.0 && ps > 180.0, "{turns:?}");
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
