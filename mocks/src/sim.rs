//! `agvloc sim`'s engine: a scenario of the simulated hall, its sensors, and seven estimators
//! run on exactly the same data, each scored against the ground truth.
//!
//! - `vision_only`: every camera frame's pose, carried to the control centre, scored at its
//!   exposure time (what vision alone measures, before any latency).
//! - `srcdkf`: the paper's SR-CDKF alone on raw vision at 5 Hz, 0.2 s late
//!   ([`agvloc_fusion::paper`]), each telegram's speeds over the cycle they were counted in.
//! - `paper`: the paper's method: the same with VLPO over the last 10 frames.
//! - `paper_literal`: the paper's method with each telegram's speeds driving the step *after*
//!   it (the paper read literally; the PLC defines them as the cycle before).
//! - `paper_tuned`: the paper's structure (10 Hz steps, VLPO, the newest frame carried to the
//!   present) given what agvloc knows: every frame at 25 Hz, 20 ms late, weighted by the
//!   covariance vision reports and its measured correlation; process noise from the error
//!   budget, the tyres' documented scale range included; the gyro bias learnt at standstill.
//! - `limit`: the best estimate the simulated sensors allow ([`crate::limit`]).
//! - `agvloc`: [`FusionCore`], the code the fusion node runs, configured only with what an
//!   installation knows or measures (`docs/accuracy.md` lists each parameter's source).
//!
//! Each estimator's output is scored at the time it describes, from the end of the scenario's
//! settling time on. Everything is a function of the seed.

use crate::calibration::{hall_target, station, Agv};
use crate::sensors::{
    simulate_chains, simulate_with, Aim, Chain, Handover, HardErrors, Reading, Recording,
    SensorModel,
};
use crate::world::Trajectory;
use agvloc_fusion::estimator::{EstimatorConfig, EstimatorStats, Validity};
use agvloc_fusion::handover::HandoverConfig;
use agvloc_fusion::kinematics::{solve, OdometryConfig};
use agvloc_fusion::mounting::Mounting;
use agvloc_fusion::node::{
    ChainSettings, FusionCore, Message, NodeConfig, NodeSettings, NodeStats, Sight,
    VisionCorrelation,
};
use agvloc_fusion::paper::{PaperConfig, PaperFusion, VisionNoise};
use agvloc_fusion::sr_cdkf::wrap;
use nalgebra::{Matrix3, Vector2, Vector3};
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardUniform};

const NS: f64 = 1e9;

/// The scenarios.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scenario {
    /// The paper's kinematic experiment (Fig. 15), after 5 s of standstill.
    PaperKinematic,
    /// The paper's static experiment (Table 1): 20 stations, the mean pose at each.
    PaperStatic,
    /// The Fig. 15 path with the camera blocked for 6 s while backing.
    TargetLoss,
    /// The Fig. 15 path with every error source of [`HardErrors`] on, the vibration's time
    /// constant unknown (drawn per seed within 0.05–1 s), and two 3 s outages.
    PaperHard,
    /// The long path past seven targets ([`crate::longpath`]), handing over between them.
    LongPath,
    /// The long path with the front camera blocked for 10 s on the straight, and the back one
    /// (with two cameras) for 10 s later.
    LongPathBlocked,
}

named_variants!(
    Scenario,
    "scenario",
    [
        ("paper-kinematic", PaperKinematic),
        ("paper-static", PaperStatic),
        ("target-loss", TargetLoss),
        ("paper-hard", PaperHard),
        ("long-path", LongPath),
        ("long-path-blocked", LongPathBlocked),
    ]
);

impl Scenario {
    /// The sensors of this scenario for `seed`, from the documented `base` model: `paper-hard`
    /// turns on the hall's error sources and draws the vibration's time constant
    /// log-uniformly within [`HARD_TAU_S`].
    pub fn model(self, base: &SensorModel, seed: u64) -> SensorModel {
        let mut m = *base;
        if self == Scenario::PaperHard {
            m.hard = HardErrors::on();
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x4841_5244_5441_5553);
            let u: f64 = StandardUniform.sample(&mut rng);
            m.vibration_tau_s = HARD_TAU_S.0 * (HARD_TAU_S.1 / HARD_TAU_S.0).powf(u);
        }
        m
    }

    /// The (front) camera's outages, path time, s.
    pub fn outages(self) -> Vec<(f64, f64)> {
        self.blocked(0)
    }

    /// When camera `camera` sees nothing, path time, s.
    pub fn blocked(self, camera: u8) -> Vec<(f64, f64)> {
        match (self, camera) {
            (Scenario::TargetLoss, 0) => vec![OUTAGE_PATH_S],
            (Scenario::PaperHard, 0) => HARD_OUTAGES_PATH_S.to_vec(),
            (Scenario::LongPathBlocked, 0) => vec![LONG_PATH_BLOCKED_S[0]],
            (Scenario::LongPathBlocked, 1) => vec![LONG_PATH_BLOCKED_S[1]],
            _ => Vec::new(),
        }
    }

    /// Whether it drives the long path past several targets.
    pub fn is_long_path(self) -> bool {
        matches!(self, Scenario::LongPath | Scenario::LongPathBlocked)
    }
}

/// `long-path-blocked`'s outages, path time, s: the front camera on the straight (a worker's
/// trolley in its line of sight), then the back one (two cameras).
pub const LONG_PATH_BLOCKED_S: [(f64, f64); 2] = [(60.0, 70.0), (120.0, 130.0)];
/// The platform's turning speed in a hand-over, °/s (the Pelco-D head of the mock platform,
/// `mock platform`: 30°/s).
pub const PLATFORM_SLEW_DPS: f64 = 30.0;
/// How often the platform node decides which target to look at, s (its 5 Hz servo loop).
pub const HANDOVER_DECIDE_S: f64 = 0.2;
/// The back camera's frames are this much later than the front one's, s (half a frame: two
/// cameras are not synchronised).
pub const BACK_CAMERA_OFFSET_S: f64 = 0.02;

/// Standstill before the paths start, s.
pub const SETTLE_S: f64 = 5.0;
/// The target-loss scenario's outage, path time, s (backing along the curve).
pub const OUTAGE_PATH_S: (f64, f64) = (8.0, 14.0);
/// `paper-hard`'s outages, path time, s: a worker walking through the line of sight, once
/// while backing and once while turning.
pub const HARD_OUTAGES_PATH_S: [(f64, f64); 2] = [(8.0, 11.0), (30.0, 33.0)];
/// The range of `paper-hard`'s vibration time constant, s.
pub const HARD_TAU_S: (f64, f64) = (0.05, 1.0);
/// Time at each static station, s (after the settling), and the part averaged, s.
pub const STATION_S: (f64, f64) = (10.0, 8.0);
/// Stations of the static scenario (the paper's Table 1).
pub const STATIONS: usize = 20;
/// Below this fraction of the time valid after settling, a method has failed.
pub const MIN_AVAILABILITY: f64 = 0.95;

/// One output of an estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Output {
    /// The time it describes, s.
    pub t_s: f64,
    /// Control-centre pose `[x, y, θ]`.
    pub pose: Vector3<f64>,
    /// Its covariance.
    pub cov: Matrix3<f64>,
    /// Validity (the paper's filters report none: `tracking` once initialised).
    pub validity: Validity,
    /// The truth at `t_s`.
    pub truth: Vector3<f64>,
}

impl Output {
    /// Position error, m.
    pub fn position_error_m(&self) -> f64 {
        (self.pose - self.truth).fixed_rows::<2>(0).norm()
    }
    /// Yaw error, rad.
    pub fn yaw_error_rad(&self) -> f64 {
        wrap(self.pose[2] - self.truth[2])
    }
    /// The normalised estimation error squared, eᵀP⁻¹e over (x, y, θ) (3 dof: 3 on average,
    /// a median of 2.37, for a consistent covariance; NaN for a singular one).
    pub fn nees(&self) -> f64 {
        let mut e = self.pose - self.truth;
        e[2] = wrap(e[2]);
        self.cov
            .cholesky()
            .map_or(f64::NAN, |c| e.dot(&c.solve(&e)))
    }
}

/// The estimators, in table order.
pub const METHODS: [&str; 7] = [
    "vision_only",
    "srcdkf",
    "paper",
    "paper_literal",
    "paper_tuned",
    "limit",
    "agvloc",
];
/// Index of `vision_only` in [`METHODS`].
pub const VISION_ONLY: usize = 0;
/// Index of `srcdkf`.
pub const SRCDKF: usize = 1;
/// Index of `paper`.
pub const PAPER: usize = 2;
/// Index of `paper_literal`.
pub const PAPER_LITERAL: usize = 3;
/// Index of `paper_tuned`.
pub const PAPER_TUNED: usize = 4;
/// Index of `limit`.
pub const LIMIT: usize = 5;
/// Index of `agvloc`.
pub const AGVLOC: usize = 6;
/// Number of methods.
pub const N_METHODS: usize = METHODS.len();

/// Scores of one estimator.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Metrics {
    /// RMS position error, mm (NaN if it failed).
    pub position_rmse_mm: f64,
    /// Largest position error, mm.
    pub position_max_mm: f64,
    /// RMS yaw error, degrees.
    pub yaw_rmse_deg: f64,
    /// Outputs per second.
    pub output_rate_hz: f64,
    /// Outputs scored.
    pub scored: usize,
    /// RMS position error over every output in the scored time, valid or not, mm (the same
    /// times for every method; agvloc's `lost` outputs count here).
    pub position_rmse_all_mm: f64,
    /// Fraction of the scored time covered by valid outputs.
    pub availability: f64,
    /// Median NEES (3 dof; 2.37 for a consistent covariance).
    pub nees_median: f64,
    /// Why its numbers are not a result: no valid output, or valid for less than
    /// [`MIN_AVAILABILITY`] of the time.
    pub failure: Option<&'static str>,
}

/// An output covers the time to the next one, up to this long, s.
const COVER_S: f64 = 0.25;

fn metrics(outputs: &[&Output], all: &[&Output], duration_s: f64) -> Metrics {
    // Time valid: each valid output covers the time to the next output (at most COVER_S).
    let mut covered = 0.0;
    for w in all.windows(2) {
        if w[0].validity.is_valid() {
            covered += (w[1].t_s - w[0].t_s).clamp(0.0, COVER_S);
        }
    }
    if let Some(last) = all.last() {
        if last.validity.is_valid() {
            covered += COVER_S.min(duration_s);
        }
    }
    let availability = (covered / duration_s.max(1e-9)).min(1.0);
    let position_rmse_all_mm = if all.is_empty() {
        f64::NAN
    } else {
        let s2 = all
            .iter()
            .map(|o| o.position_error_m().powi(2))
            .sum::<f64>();
        (s2 / all.len() as f64).sqrt() * 1e3
    };
    let n = outputs.len();
    if n == 0 {
        return Metrics {
            position_rmse_mm: f64::NAN,
            position_max_mm: f64::NAN,
            yaw_rmse_deg: f64::NAN,
            nees_median: f64::NAN,
            failure: Some("no valid output"),
            position_rmse_all_mm,
            ..Metrics::default()
        };
    }
    let p2 = outputs
        .iter()
        .map(|o| o.position_error_m().powi(2))
        .sum::<f64>();
    let y2 = outputs
        .iter()
        .map(|o| o.yaw_error_rad().powi(2))
        .sum::<f64>();
    let mut nees: Vec<f64> = outputs.iter().map(|o| o.nees()).collect();
    nees.sort_by(f64::total_cmp);
    Metrics {
        position_rmse_mm: (p2 / n as f64).sqrt() * 1e3,
        position_max_mm: outputs
            .iter()
            .map(|o| o.position_error_m())
            .fold(0.0, f64::max)
            * 1e3,
        yaw_rmse_deg: (y2 / n as f64).sqrt().to_degrees(),
        output_rate_hz: n as f64 / duration_s.max(1e-9),
        scored: n,
        position_rmse_all_mm,
        availability,
        nees_median: nees[n / 2],
        failure: (availability < MIN_AVAILABILITY)
            .then_some("valid for less than 95 % of the time after settling"),
    }
}

/// How agvloc did without the target.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DeadReckoning {
    /// The outage, s.
    pub outage_s: f64,
    /// Largest error of the valid outputs during the outage (still `tracking` in its first
    /// second, then `dead_reckoning`), mm.
    pub max_error_mm: f64,
    /// Error 5 s into the outage, mm.
    pub error_at_5s_mm: f64,
    /// Time reported `dead_reckoning`, s.
    pub dead_reckoning_s: f64,
    /// Time reported `lost`, s.
    pub lost_s: f64,
    /// Outputs marked valid while the age of the last fix was beyond the limit (must be 0).
    pub valid_past_limit: usize,
    /// From the outage's end to agvloc's first `tracking` output after it, s (∞: never).
    pub back_to_tracking_s: f64,
}

/// One hand-over and agvloc across it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandoverScore {
    /// The platform's turn.
    pub handover: Handover,
    /// Largest position error of agvloc's valid outputs from the decision to
    /// [`HANDOVER_AFTER_S`] after the turn, mm (NaN: none valid).
    pub max_error_mm: f64,
    /// Time in that window without a valid output, s.
    pub invalid_s: f64,
}

/// How long after a hand-over's turn its window lasts, s: the new target's first fixes.
pub const HANDOVER_AFTER_S: f64 = 2.0;

/// Why the limit row is empty on the long path.
pub const LIMIT_NOT_MODELLED: &str = "not modelled for several targets or two cameras";

fn handover_score(h: &Handover, agvloc: &[Output]) -> HandoverScore {
    let (from, to) = (h.t_s, h.t_s + h.turn_s + HANDOVER_AFTER_S);
    let mut max = f64::NAN;
    let mut invalid_s = 0.0;
    for w in agvloc.windows(2) {
        let o = &w[0];
        if o.t_s < from || o.t_s >= to {
            continue;
        }
        if o.validity.is_valid() {
            max = max.max(o.position_error_m() * 1e3);
        } else {
            invalid_s += (w[1].t_s - o.t_s).min(to - o.t_s);
        }
    }
    HandoverScore {
        handover: *h,
        max_error_mm: max,
        invalid_s,
    }
}

/// The back chain's settings as its calibration gives them, written as the front one's are.
pub fn chain_settings(back: &Agv) -> ChainSettings {
    let p = Pipelines::for_agv(back);
    let (x, y) = Pipelines::mounting_mm(back.belief.mounting);
    ChainSettings {
        mounting: agvloc_fusion::node::mounting_from_mm(x, y),
        vision_vibration_mm: p.agvloc_vision_vibration.0,
        vision_vibration_deg: p.agvloc_vision_vibration.1,
        vision_vibration_at_m: p.agvloc_vision_vibration_at_m,
        vision_correlation: p.agvloc_vision_correlation,
        relation_sd: agvloc_fusion::relation::DEFAULT_PRIOR_SD,
    }
}

/// One static station.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Station {
    /// The true control-centre pose.
    pub truth: Vector3<f64>,
    /// Camera–target distance, m.
    pub distance_m: f64,
    /// Error of the mean pose per method (position mm, yaw degrees), in [`METHODS`] order.
    pub errors: [(f64, f64); N_METHODS],
}

/// A scenario's result.
#[derive(Debug, Clone)]
pub struct Report {
    /// The scenario.
    pub scenario: Scenario,
    /// The seed.
    pub seed: u64,
    /// Simulated time, s.
    pub duration_s: f64,
    /// Scores per method, in [`METHODS`] order.
    pub methods: [Metrics; N_METHODS],
    /// Behaviour in each outage (target-loss, paper-hard).
    pub outages: Vec<DeadReckoning>,
    /// Stations (the static scenario).
    pub stations: Vec<Station>,
    /// All outputs per method (the kinematic scenarios), for plots.
    pub outputs: [Vec<Output>; N_METHODS],
    /// The truth every 0.1 s, for plots.
    pub truth: Vec<(f64, Vector3<f64>)>,
    /// The simulated AGV: its hardware and its calibration.
    pub agv: Agv,
    /// Cameras on the AGV (2: front and back).
    pub cameras: u8,
    /// The back camera's chain, its hardware and calibration (two cameras).
    pub back: Option<Agv>,
    /// With two cameras, agvloc while one camera was blocked (the camera, and the block
    /// scored like an outage; the other camera still sees).
    pub camera_blocks: Vec<(u8, DeadReckoning)>,
    /// Every hand-over after the settling, with how agvloc did across it (the long path).
    pub handovers: Vec<HandoverScore>,
    /// agvloc's node counters: the vision it took and used per camera (kinematic scenarios).
    pub agvloc_node: NodeStats,
    /// agvloc's estimator counters (kinematic scenarios).
    pub agvloc_stats: EstimatorStats,
    /// agvloc's odometry scale estimate at the end, and its σ (kinematic scenarios).
    pub agvloc_scale: (f64, f64),
    /// agvloc's estimate of the relation between the chains at the end (two cameras).
    pub agvloc_relation: Option<agvloc_fusion::relation::RelationEstimate>,
}

impl Report {
    /// The target-loss scenario's outage.
    pub fn dead_reckoning(&self) -> Option<&DeadReckoning> {
        self.outages.first()
    }
}

/// agvloc's output rate in the simulator, Hz (the IMU's).
pub const AGVLOC_RATE_HZ: f64 = 60.0;

/// `v` as it reads back once printed with `decimals` decimals (what a file or a flag holds).
pub fn written(v: f64, decimals: usize) -> f64 {
    format!("{v:.decimals$}").parse().unwrap_or(v)
}

/// Latencies and rates of the pipelines.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pipelines {
    /// The paper's vision: every n-th camera frame (25 Hz / 5), ready after this long, s.
    pub paper_vision: (u64, f64),
    /// agvloc's vision: every frame, ready after this long, s.
    pub agvloc_vision_s: f64,
    /// PLC telegram transport latency, s.
    pub odometry_s: f64,
    /// IMU transport latency, s.
    pub imu_s: f64,
    /// How agvloc's node takes vision's correlation in time, as `calibrate vibration`
    /// measured it on a standstill recording and printed it for the node's flags.
    pub agvloc_vision_correlation: VisionCorrelation,
    /// The vibration beyond what vision reports, as printed likewise: position σ (mm) and
    /// yaw σ (degrees).
    pub agvloc_vision_vibration: (f64, f64),
    /// … measured at the standstill this far from the target, m (0: not grown with distance).
    pub agvloc_vision_vibration_at_m: f64,
    /// The tyres' documented scale range, relative (what an integrator knows of them).
    pub tyre_scale_range: f64,
    /// agvloc's estimator settings (the defaults `agvloc fusion` runs with).
    pub agvloc_estimator: EstimatorConfig,
    /// The back camera's chain as its calibration gives it (two cameras), or none.
    pub back: Option<ChainSettings>,
}

impl Pipelines {
    /// The pipelines of `agv`: its measured vibration (independent frames if the
    /// measurement failed).
    pub fn for_agv(agv: &Agv) -> Self {
        // As `calibrate vibration` prints them for the node's flags.
        let (correlation, vibration, at_m) = match &agv.vibration {
            Ok(f) => {
                let e = (f.extra_sd[0].powi(2) + f.extra_sd[1].powi(2)).sqrt() / 2f64.sqrt();
                (
                    VisionCorrelation {
                        share: written(f.correlation.share, 2),
                        tau_s: written(f.correlation.tau_s, 3),
                    },
                    (written(e * 1e3, 3), written(f.extra_sd[2].to_degrees(), 5)),
                    // The standstill stood in front of the one target of the calibrations.
                    written(
                        f.distance_m(&agvloc_fusion::handover::Placement {
                            id: 1,
                            centre_m: crate::calibration::hall_target().centre_m,
                            normal_rad: 0.0,
                        }),
                        2,
                    ),
                )
            }
            Err(_) => (VisionCorrelation::default(), (0.0, 0.0), 0.0),
        };
        Self {
            agvloc_vision_correlation: correlation,
            agvloc_vision_vibration: vibration,
            agvloc_vision_vibration_at_m: at_m,
            tyre_scale_range: agv.model.tyre_scale_range,
            ..Self::default()
        }
    }

    /// agvloc's fusion node as the simulator runs it, and as `agvloc fusion` runs with
    /// [`Pipelines::agvloc_flags`]: the rotation centre as the calibration file writes it
    /// (`mounting`, to 0.1 µm), vision weighed for its measured vibration, the estimator's
    /// defaults, poses at 60 Hz of message time.
    pub fn agvloc_settings(&self, mounting: Mounting) -> NodeSettings {
        let (x, y) = Self::mounting_mm(mounting);
        NodeSettings {
            rate_hz: AGVLOC_RATE_HZ,
            mounting: agvloc_fusion::node::mounting_from_mm(x, y),
            vision_vibration_mm: self.agvloc_vision_vibration.0,
            vision_vibration_deg: self.agvloc_vision_vibration.1,
            vision_vibration_at_m: self.agvloc_vision_vibration_at_m,
            vision_correlation: self.agvloc_vision_correlation,
            estimator: self.agvloc_estimator,
            back: self.back,
        }
    }

    fn mounting_mm(mounting: Mounting) -> (f64, f64) {
        let b = mounting.rotation_centre_body_m * 1e3;
        (written(b[0], 4), written(b[1], 4))
    }

    /// The node's configuration ([`Pipelines::agvloc_settings`]).
    pub fn agvloc_node(&self, mounting: Mounting) -> NodeConfig {
        self.agvloc_settings(mounting).config()
    }

    /// The `agvloc fusion` flags that run the same node.
    pub fn agvloc_flags(&self, mounting: Mounting) -> Vec<String> {
        let (x, y) = Self::mounting_mm(mounting);
        let c = self.agvloc_vision_correlation;
        let (mm, deg) = self.agvloc_vision_vibration;
        vec![
            "--rate-hz".into(),
            format!("{AGVLOC_RATE_HZ}"),
            "--rotation-centre-mm".into(),
            format!("{x},{y}"),
            "--vision-vibration-mm".into(),
            format!("{mm}"),
            "--vision-vibration-deg".into(),
            format!("{deg}"),
            "--vision-vibration-at-m".into(),
            format!("{}", self.agvloc_vision_vibration_at_m),
            "--vision-correlation".into(),
            format!("{},{}", c.share, c.tau_s),
        ]
        .into_iter()
        .chain(self.back.iter().flat_map(|b| {
            let (x, y) = Self::mounting_mm(b.mounting);
            let c = b.vision_correlation;
            [
                "--back-rotation-centre-mm".into(),
                format!("{x},{y}"),
                "--back-vision-vibration-mm".into(),
                format!("{}", b.vision_vibration_mm),
                "--back-vision-vibration-deg".into(),
                format!("{}", b.vision_vibration_deg),
                "--back-vision-vibration-at-m".into(),
                format!("{}", b.vision_vibration_at_m),
                "--back-vision-correlation".into(),
                format!("{},{}", c.share, c.tau_s),
                "--back-relation-sd".into(),
                format!("{},{}", b.relation_sd[0], b.relation_sd[1]),
            ]
        }))
        .collect()
    }

    /// `paper_tuned`: the paper's structure with agvloc's knowledge. Process noise per 0.1 s
    /// step from an odometry error budget of 1 cm/s per wheel component over four wheels
    /// (5 mm/s: 0.5 mm per step; agvloc measures about half that online) with agvloc's
    /// 0.5 mm/√s floor (0.16 mm per step); yaw from the gyro's 0.007 °/√s and agvloc's
    /// 0.1 mrad/√s (0.05 mrad per step); the tyres' documented scale range as a uniform
    /// spread (±3 %: σ 1.7 % of the distance moved); vision's reported covariance with the
    /// measured vibration added (in the control centre's frame) and its correlation; agvloc's
    /// χ² gate; the gyro bias learnt at standstill; with two cameras, the back one's own
    /// vibration and correlation, as agvloc has them.
    pub fn paper_tuned(&self) -> PaperConfig {
        let (mm, deg) = self.agvloc_vision_vibration;
        let (m, r) = (mm * 1e-3, deg.to_radians());
        let estimator = self.agvloc_estimator;
        let back_vision = self.back.map(|b| {
            let (m, r) = (
                b.vision_vibration_mm * 1e-3,
                b.vision_vibration_deg.to_radians(),
            );
            (
                b.vision_correlation,
                Matrix3::from_diagonal(&Vector3::new(m * m, m * m, r * r)),
                0.0,
            )
        });
        PaperConfig {
            process_sd: [0.000_52, 0.000_52, 0.000_05],
            process_speed_fraction: self.tyre_scale_range / 3f64.sqrt(),
            vision: VisionNoise::Reported(self.agvloc_vision_correlation),
            gyro_bias_tau_s: estimator.imu_bias_tau_s,
            gate_chi2: estimator.gate_chi2,
            vision_extra_cov: Matrix3::from_diagonal(&Vector3::new(m * m, m * m, r * r)),
            // The vibration the same at every distance: given agvloc's growth with distance
            // too, this row did worse on 6 of 10 seeds of `--vision render` (median 4.70 mm
            // against 3.59; docs/accuracy.md), so it keeps its better setting.
            vision_vibration_at_m: 0.0,
            back_vision,
            ..PaperConfig::default()
        }
    }
}

impl Default for Pipelines {
    fn default() -> Self {
        Self {
            paper_vision: (5, 0.2),
            agvloc_vision_s: 0.02,
            odometry_s: 0.01,
            imu_s: 0.002,
            agvloc_vision_correlation: VisionCorrelation::default(),
            agvloc_vision_vibration: (0.0, 0.0),
            agvloc_vision_vibration_at_m: 0.0,
            tyre_scale_range: SensorModel::default().tyre_scale_range,
            agvloc_estimator: EstimatorConfig::default(),
            back: None,
        }
    }
}

#[derive(Debug, Clone, Copy)]
enum Msg {
    Twist(agvloc_fusion::kinematics::Odometry),
    Yaw(f64),
    Vision(u8, Vector3<f64>, Matrix3<f64>, Option<Sight>),
}

/// Where a reading's topic stands in the fusion node's merge of messages published at the same
/// time: `odometry/twist`, `imu/sample`, `vision/pose`, then the rest (`platform/state`).
pub fn merge_rank(r: &Reading) -> u8 {
    match r {
        Reading::Wheels { .. } => 0,
        Reading::YawRate(_) => 1,
        Reading::Vision { .. } => 2,
        Reading::Platform(_) => 3,
    }
}

/// The events each pipeline sees, in arrival order: (arrival ns, event ns, message).
fn arrivals(
    rec: &Recording,
    vision: Option<(u64, f64)>,
    p: &Pipelines,
    control_centre: bool,
) -> Vec<(u64, u64, Msg)> {
    let odo = OdometryConfig::default();
    let mut out = Vec::with_capacity(rec.events.len());
    for e in &rec.events {
        let mut arrival = arrival_ns(e, p);
        let msg = match e.reading {
            Reading::Wheels {
                steer_rad,
                speed_mps,
            } => Msg::Twist(solve(&rec.geometry, steer_rad, speed_mps, &odo)),
            Reading::YawRate(w) => Msg::Yaw(w),
            Reading::Vision {
                frame,
                camera,
                target,
                pose,
                cov,
            } => {
                let (every, latency) = vision.unwrap_or((1, p.agvloc_vision_s));
                if frame % every.max(1) != 0 {
                    continue;
                }
                arrival = e.t_ns + (latency * NS).round() as u64;
                let (x, c) = if control_centre {
                    let Some(m) = rec.mounting_of(camera) else {
                        continue;
                    };
                    m.to_control_centre(&pose, &cov)
                } else {
                    (pose, cov)
                };
                // Where the rotation centre saw its target from, as a deployed fusion node
                // works it out: the pose vision gave, the placement it believes.
                let sight = rec
                    .placements
                    .iter()
                    .find(|p| p.id == target)
                    .map(|p| Sight::of(p, &pose.xy()));
                Msg::Vision(camera, x, c, sight)
            }
            Reading::Platform(_) => continue,
        };
        out.push((arrival, merge_rank(&e.reading), e.t_ns, msg));
    }
    // As the fusion node merges them: by arrival (publish time), then topic, then sequence
    // (stable: a topic's messages keep their order).
    out.sort_by_key(|m| (m.0, m.1));
    out.into_iter().map(|(a, _, t, m)| (a, t, m)).collect()
}

fn output(
    rec: &Recording,
    t_ns: u64,
    pose: Vector3<f64>,
    cov: Matrix3<f64>,
    v: Validity,
) -> Output {
    Output {
        t_s: t_ns as f64 / NS,
        pose,
        cov,
        validity: v,
        truth: rec.truth_at(t_ns),
    }
}

/// What [`run_methods`] gives.
#[derive(Debug, Clone)]
pub struct MethodsRun {
    /// Outputs per method, in [`METHODS`] order.
    pub outputs: [Vec<Output>; N_METHODS],
    /// agvloc's estimator counters at the end.
    pub agvloc_stats: EstimatorStats,
    /// agvloc's odometry scale estimate at the end, and its σ.
    pub agvloc_scale: (f64, f64),
    /// agvloc's estimate of the relation between the chains at the end (two cameras).
    pub agvloc_relation: Option<agvloc_fusion::relation::RelationEstimate>,
    /// agvloc's node counters at the end.
    pub agvloc_node: NodeStats,
}

/// The fusion node's message for an odometry solution at `t_ns`, as the PLC driver's
/// `odometry/twist` gives it: slip flagged, a bad wheel's twist invalid (none).
pub fn twist_message(t_ns: u64, o: &agvloc_fusion::kinematics::Odometry) -> Option<Message> {
    o.bad_wheel.is_none().then_some(Message::Twist {
        t_ns,
        twist: o.twist,
        cov: o.covariance,
        slip: o.slip,
    })
}

/// Runs the seven estimators over a recording made with `model`'s sensors.
pub fn run_methods(rec: &Recording, pipelines: &Pipelines, model: &SensorModel) -> MethodsRun {
    let mut vision_only = Vec::new();
    for e in &rec.events {
        if let Reading::Vision {
            camera, pose, cov, ..
        } = e.reading
        {
            if let Some(m) = rec.mounting_of(camera) {
                let (cc, c) = m.to_control_centre(&pose, &cov);
                vision_only.push(output(rec, e.t_ns, cc, c, Validity::Tracking));
            }
        }
    }
    let paper = |config: PaperConfig, vision: Option<(u64, f64)>| {
        let mut f = PaperFusion::new(config);
        let mut outs = Vec::new();
        for (_, t, m) in arrivals(rec, vision, pipelines, true) {
            match m {
                Msg::Twist(o) => {
                    if let Ok(Some((x, c))) = f.on_odometry(t, o.twist) {
                        outs.push(output(rec, t, x, c, Validity::Tracking));
                    }
                }
                Msg::Yaw(w) => f.on_yaw_rate(t, w),
                Msg::Vision(camera, x, c, sight) => f.on_camera_vision(camera, t, x, c, sight),
            }
        }
        outs
    };
    let paper_vision = Some(pipelines.paper_vision);
    let srcdkf = paper(
        PaperConfig {
            use_vlpo: false,
            ..PaperConfig::default()
        },
        paper_vision,
    );
    let paper_method = paper(PaperConfig::default(), paper_vision);
    let literal = paper(
        PaperConfig {
            speeds_over_previous_cycle: false,
            ..PaperConfig::default()
        },
        paper_vision,
    );
    let tuned = paper(pipelines.paper_tuned(), None);
    // The limit models one camera on one target.
    let limit = if rec.handovers.is_empty() && rec.back_mounting.is_none() {
        crate::limit::run(rec, model, &hall_target())
    } else {
        Vec::new()
    };
    let mut node = FusionCore::new(pipelines.agvloc_node(rec.mounting));
    let mut agvloc = Vec::new();
    let mut scale = (0.0, f64::NAN);
    for (_, t_ns, m) in arrivals(rec, None, pipelines, false) {
        let message = match m {
            Msg::Twist(o) => match twist_message(t_ns, &o) {
                Some(m) => m,
                None => continue,
            },
            Msg::Yaw(omega_radps) => Message::YawRate { t_ns, omega_radps },
            Msg::Vision(camera, pose, cov, sight) => Message::Vision {
                t_ns,
                camera,
                pose,
                cov,
                sight,
            },
        };
        // Output at 60 Hz of message time, scored at the time it describes.
        if let Ok(Some(e)) = node.push(message) {
            scale = e.odometry_scale;
            agvloc.push(output(rec, e.t_ns, e.pose, e.cov, e.validity));
        }
    }
    MethodsRun {
        outputs: [
            vision_only,
            srcdkf,
            paper_method,
            literal,
            tuned,
            limit,
            agvloc,
        ],
        agvloc_stats: node.estimator().stats(),
        agvloc_scale: scale,
        agvloc_relation: node.chain_relation(),
        agvloc_node: node.stats(),
    }
}

/// Each estimator's metrics over its valid outputs from `from_s` to `to_s` (what
/// [`run`] reports).
pub fn score(outputs: &[Vec<Output>; N_METHODS], from_s: f64, to_s: f64) -> [Metrics; N_METHODS] {
    std::array::from_fn(|i| {
        let all: Vec<&Output> = outputs[i]
            .iter()
            .filter(|o| o.t_s >= from_s && o.t_s <= to_s)
            .collect();
        let scored: Vec<&Output> = all
            .iter()
            .copied()
            .filter(|o| o.validity.is_valid())
            .collect();
        metrics(&scored, &all, to_s - from_s)
    })
}

/// The simulated sensors of a kinematic scenario on `agv` (the static one is taken as
/// paper-kinematic), and its end, s.
pub fn kinematic_recording(
    scenario: Scenario,
    agv: &Agv,
    duration_s: Option<f64>,
) -> (Recording, f64) {
    if scenario.is_long_path() {
        return hall_recording(scenario, agv, None, duration_s);
    }
    let path = Trajectory::paper_fig15().delayed(SETTLE_S);
    let end = duration_s.map_or(path.duration_s(), |d| d + SETTLE_S);
    let occlusions: Vec<(f64, f64)> = scenario
        .outages()
        .iter()
        .map(|(a, b)| (a + SETTLE_S, b + SETTLE_S))
        .collect();
    let mut rng = agv.rng.clone();
    let rec = simulate_with(
        &path,
        &hall_target(),
        &occlusions,
        end,
        &agv.model,
        &agv.hardware,
        &agv.belief,
        &mut rng,
    );
    (rec, end)
}

/// The hand-over rule's settings for `model`'s cameras: their band and view angle.
pub fn handover_config(model: &SensorModel) -> HandoverConfig {
    HandoverConfig {
        range_m: model.range_m,
        max_view_rad: model.max_view_rad,
        ..HandoverConfig::default()
    }
}

/// The simulated sensors of the long path ([`crate::longpath`]) on `agv`, with its back camera
/// chain if `back` is given, and its end, s. The targets' placements are drawn from the AGV's
/// seed.
pub fn hall_recording(
    scenario: Scenario,
    agv: &Agv,
    back: Option<&Agv>,
    duration_s: Option<f64>,
) -> (Recording, f64) {
    let path = crate::longpath::path().delayed(SETTLE_S);
    let end = duration_s.map_or(path.duration_s(), |d| d + SETTLE_S);
    let shift = |c: u8| -> Vec<(f64, f64)> {
        scenario
            .blocked(c)
            .iter()
            .map(|(a, b)| (a + SETTLE_S, b + SETTLE_S))
            .collect()
    };
    let (front_blocked, back_blocked) = (shift(0), shift(1));
    let targets = crate::longpath::hall(agv.seed);
    let aim = Aim::Hall {
        targets: &targets,
        handover: handover_config(&agv.model),
        slew_radps: PLATFORM_SLEW_DPS.to_radians(),
        decide_every_s: HANDOVER_DECIDE_S,
    };
    let front = Chain {
        camera: 0,
        hardware: &agv.hardware,
        belief: &agv.belief,
        occlusions: &front_blocked,
        offset_s: 0.0,
    };
    let back = back.map(|b| Chain {
        camera: 1,
        hardware: &b.hardware,
        belief: &b.belief,
        occlusions: &back_blocked,
        offset_s: BACK_CAMERA_OFFSET_S,
    });
    let mut rng = agv.rng.clone();
    let rec = simulate_chains(
        &path,
        &aim,
        (&front, back.as_ref()),
        end,
        &agv.model,
        &mut rng,
    );
    (rec, end)
}

/// When an event reaches the bus in agvloc's pipelines, ns after the start.
pub fn arrival_ns(e: &crate::sensors::Event, p: &Pipelines) -> u64 {
    let latency = match e.reading {
        Reading::Vision { .. } => p.agvloc_vision_s,
        Reading::Wheels { .. } => p.odometry_s,
        Reading::YawRate(_) => p.imu_s,
        Reading::Platform(_) => 0.0,
    };
    e.t_ns + (latency * NS).round() as u64
}

/// Runs a scenario on a calibrated AGV ([`crate::calibration::calibrated_agv`], with the
/// scenario's [`Scenario::model`]). `duration_s` shortens (or lengthens, standing still) the
/// kinematic scenarios' path; `progress` is told the fraction done.
pub fn run(
    scenario: Scenario,
    agv: &Agv,
    duration_s: Option<f64>,
    progress: &mut dyn FnMut(f64),
) -> Report {
    run_cameras(scenario, agv, None, duration_s, progress)
}

/// [`run`] with the AGV's back camera chain too (`back`, from
/// [`crate::calibration::calibrated_back_chain`]): the long path's scenarios only (the paper's
/// have one camera and one target, and take none).
pub fn run_cameras(
    scenario: Scenario,
    agv: &Agv,
    back: Option<&Agv>,
    duration_s: Option<f64>,
    progress: &mut dyn FnMut(f64),
) -> Report {
    run_cameras_with(
        scenario,
        agv,
        back,
        agvloc_fusion::relation::DEFAULT_PRIOR_SD,
        duration_s,
        progress,
    )
}

/// [`run_cameras`] with agvloc's fusion learning the two chains' relation from the prior
/// `relation_sd` ([mm, degrees]; an instrument: [0, 0] takes the calibrations at their word,
/// as before the fusion learnt it).
pub fn run_cameras_with(
    scenario: Scenario,
    agv: &Agv,
    back: Option<&Agv>,
    relation_sd: [f64; 2],
    duration_s: Option<f64>,
    progress: &mut dyn FnMut(f64),
) -> Report {
    let mut pipelines = Pipelines::for_agv(agv);
    let back = back.filter(|_| scenario.is_long_path());
    pipelines.back = back.map(|b| ChainSettings {
        relation_sd,
        ..chain_settings(b)
    });
    let seed = agv.seed;
    match scenario {
        Scenario::PaperKinematic
        | Scenario::TargetLoss
        | Scenario::PaperHard
        | Scenario::LongPath
        | Scenario::LongPathBlocked => {
            progress(0.0);
            let (rec, end) = if scenario.is_long_path() {
                hall_recording(scenario, agv, back, duration_s)
            } else {
                kinematic_recording(scenario, agv, duration_s)
            };
            progress(0.4);
            let run = run_methods(&rec, &pipelines, &agv.model);
            progress(1.0);
            // An outage of the fusion is one of every camera: with two, none is.
            let outages = if back.is_some() {
                Vec::new()
            } else {
                scenario
                    .outages()
                    .iter()
                    .map(|(a, b)| (a + SETTLE_S, b + SETTLE_S))
                    .filter(|(a, _)| *a < end)
                    .map(|o| dead_reckoning(&run.outputs[AGVLOC], o))
                    .collect()
            };
            let mut methods = score(&run.outputs, SETTLE_S, end);
            if scenario.is_long_path() {
                methods[LIMIT].failure = Some(LIMIT_NOT_MODELLED);
            }
            // With two cameras, how agvloc did while each was blocked.
            let camera_blocks = match back {
                Some(_) => (0..2u8)
                    .flat_map(|c| {
                        scenario
                            .blocked(c)
                            .into_iter()
                            .map(move |(a, b)| (c, (a + SETTLE_S, b + SETTLE_S)))
                    })
                    .filter(|(_, (a, _))| *a < end)
                    .map(|(c, o)| (c, dead_reckoning(&run.outputs[AGVLOC], o)))
                    .collect(),
                None => Vec::new(),
            };
            let handovers = rec
                .handovers
                .iter()
                .filter(|h| h.t_s >= SETTLE_S)
                .map(|h| handover_score(h, &run.outputs[AGVLOC]))
                .collect();
            Report {
                scenario,
                seed,
                duration_s: end,
                methods,
                cameras: 1 + u8::from(back.is_some()),
                back: back.cloned(),
                camera_blocks,
                handovers,
                agvloc_node: run.agvloc_node,
                outages,
                stations: Vec::new(),
                truth: rec
                    .truth
                    .iter()
                    .step_by(100)
                    .map(|s| (s.t_s, s.pose))
                    .collect(),
                outputs: run.outputs,
                agv: agv.clone(),
                agvloc_stats: run.agvloc_stats,
                agvloc_scale: run.agvloc_scale,
                agvloc_relation: run.agvloc_relation,
            }
        }
        Scenario::PaperStatic => {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5747_4154_494f_4e53);
            let mut u = || -> f64 { StandardUniform.sample(&mut rng) };
            let end = SETTLE_S + duration_s.unwrap_or(STATION_S.0);
            let mut stations = Vec::with_capacity(STATIONS);
            for k in 0..STATIONS {
                let (start, d) = station(&mut u);
                let forward = Trajectory::paper_fig15().camera_forward_m;
                let tr = Trajectory::standing(start, end, forward);
                // The same AGV at every station; the noise of each its own.
                let mut noise = ChaCha8Rng::seed_from_u64(seed.wrapping_add(k as u64));
                let rec = simulate_with(
                    &tr,
                    &hall_target(),
                    &[],
                    end,
                    &agv.model,
                    &agv.hardware,
                    &agv.belief,
                    &mut noise,
                );
                let outputs = run_methods(&rec, &pipelines, &agv.model).outputs;
                let from = end - STATION_S.1.min(end - SETTLE_S);
                let errors = std::array::from_fn(|i| {
                    let tail: Vec<&Output> = outputs[i]
                        .iter()
                        .filter(|o| o.t_s >= from && o.validity.is_valid())
                        .collect();
                    mean_error(&tail, &start)
                });
                stations.push(Station {
                    truth: start,
                    distance_m: d,
                    errors,
                });
                progress((k + 1) as f64 / STATIONS as f64);
            }
            let methods = std::array::from_fn(|i| {
                let n = stations.len() as f64;
                let p: Vec<f64> = stations.iter().map(|s| s.errors[i].0).collect();
                let y2 = stations.iter().map(|s| s.errors[i].1.powi(2)).sum::<f64>();
                Metrics {
                    position_rmse_mm: (p.iter().map(|v| v * v).sum::<f64>() / n).sqrt(),
                    position_max_mm: p.iter().copied().fold(0.0, f64::max),
                    yaw_rmse_deg: (y2 / n).sqrt(),
                    output_rate_hz: 0.0,
                    scored: stations.len(),
                    availability: 1.0,
                    position_rmse_all_mm: f64::NAN,
                    nees_median: f64::NAN,
                    failure: p
                        .iter()
                        .any(|v| v.is_nan())
                        .then_some("no valid output at a station"),
                }
            });
            Report {
                scenario,
                seed,
                duration_s: end * STATIONS as f64,
                methods,
                outages: Vec::new(),
                stations,
                outputs: Default::default(),
                truth: Vec::new(),
                agv: agv.clone(),
                cameras: 1,
                back: None,
                camera_blocks: Vec::new(),
                handovers: Vec::new(),
                agvloc_node: NodeStats::default(),
                agvloc_stats: EstimatorStats::default(),
                agvloc_scale: (0.0, f64::NAN),
                agvloc_relation: None,
            }
        }
    }
}

/// The mean pose's error (position mm, yaw degrees), NaN without outputs.
fn mean_error(outputs: &[&Output], truth: &Vector3<f64>) -> (f64, f64) {
    if outputs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = outputs.len() as f64;
    let p = outputs
        .iter()
        .map(|o| o.pose.fixed_rows::<2>(0).into_owned())
        .sum::<Vector2<f64>>()
        / n;
    let y = outputs
        .iter()
        .map(|o| wrap(o.pose[2] - truth[2]))
        .sum::<f64>()
        / n;
    ((p - truth.fixed_rows::<2>(0)).norm() * 1e3, y.to_degrees())
}

fn dead_reckoning(outputs: &[Output], outage: (f64, f64)) -> DeadReckoning {
    let mut dr = DeadReckoning {
        outage_s: outage.1 - outage.0,
        ..DeadReckoning::default()
    };
    let mut at5: Option<(f64, f64)> = None;
    for w in outputs.windows(2) {
        let (o, dt) = (&w[0], w[1].t_s - w[0].t_s);
        if o.t_s < outage.0 || o.t_s >= outage.1 {
            continue;
        }
        match o.validity {
            Validity::DeadReckoning => dr.dead_reckoning_s += dt,
            Validity::Lost => dr.lost_s += dt,
            _ => {}
        }
        if o.validity.is_valid() {
            dr.max_error_mm = dr.max_error_mm.max(o.position_error_m() * 1e3);
        }
        // The last fix was exposed before the outage began.
        if o.validity.is_valid() && o.t_s - outage.0 > 5.0 + 0.05 {
            dr.valid_past_limit += 1;
        }
        let into = o.t_s - outage.0;
        if into <= 5.0 && at5.is_none_or(|(t, _)| into > t) {
            at5 = Some((into, o.position_error_m() * 1e3));
        }
    }
    dr.error_at_5s_mm = at5.map_or(f64::NAN, |(_, e)| e);
    dr.back_to_tracking_s = outputs
        .iter()
        .find(|o| o.t_s >= outage.1 && o.validity == Validity::Tracking)
        .map_or(f64::INFINITY, |o| o.t_s - outage.1);
    dr
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::{calibrated_agv, Method, Procedure};
    use crate::sensors::SensorModel;

    fn agv(model: &SensorModel, method: Method, seed: u64) -> Agv {
        calibrated_agv(model, method, &Procedure::default(), seed).unwrap()
    }

    fn kinematic(seed: u64) -> Report {
        let a = agv(&SensorModel::default(), Method::Agvloc, seed);
        run(Scenario::PaperKinematic, &a, None, &mut |_| {})
    }

    #[test]
    fn scenario_names_round_trip_and_unknown_ones_are_refused() {
        for (n, s) in Scenario::ALL {
            assert_eq!(n.parse::<Scenario>(), Ok(s));
            assert_eq!(s.to_string(), n);
        }
        let e = "paper".parse::<Scenario>().unwrap_err();
        assert!(e.contains("paper-kinematic"), "{e}");
    }

    #[test]
    fn the_papers_finding_holds_and_agvloc_beats_it() {
        for seed in 2..=4 {
            let r = kinematic(seed);
            let e = r.methods.map(|m| m.position_rmse_mm);
            let (vision, srcdkf, paper, literal) =
                (e[VISION_ONLY], e[SRCDKF], e[PAPER], e[PAPER_LITERAL]);
            // The paper: VLPO + SR-CDKF improves on SR-CDKF alone, which improves on vision.
            assert!(
                paper < srcdkf && srcdkf < vision,
                "seed {seed}: {:?}",
                r.methods
            );
            // Reading the telegram as the PLC defines it is worth something to the paper.
            assert!(paper < literal, "seed {seed}: {paper} vs {literal}");
            // agvloc: better than the paper's method on the same data, at 60 Hz.
            assert!(
                e[AGVLOC] <= 0.5 * paper,
                "seed {seed}: {} vs {paper}",
                e[AGVLOC]
            );
            assert!(r.methods[AGVLOC].output_rate_hz > 59.0);
            assert!((r.methods[PAPER].output_rate_hz - 10.0).abs() < 0.1);
            // The limit is not far: within a third either way on one seed.
            let q = e[AGVLOC] / e[LIMIT];
            assert!((0.67..1.5).contains(&q), "seed {seed}: agvloc/limit {q}");
            // The tyres' scale is learnt while driving (true speed = (1 + k) × reported).
            let tyre = r.agv.hardware.tyre_scale;
            let k = r.agvloc_scale.0;
            assert!((k + tyre).abs() < 0.003, "seed {seed}: k {k}, tyres {tyre}");
            // Every method valid all the time, none failed; agvloc's covariance consistent.
            assert!(r
                .methods
                .iter()
                .all(|m| m.failure.is_none() && m.availability > 0.99));
            let nees = r.methods[AGVLOC].nees_median;
            assert!((0.5..6.0).contains(&nees), "seed {seed}: NEES {nees}");
        }
    }

    #[test]
    fn paper_hard_never_locks_out_and_comes_back_after_every_outage() {
        for seed in 1..=3 {
            let model = Scenario::PaperHard.model(&SensorModel::default(), seed);
            assert!(model.hard.outliers.0 > 0.0);
            assert!((HARD_TAU_S.0..=HARD_TAU_S.1).contains(&model.vibration_tau_s));
            let a = agv(&model, Method::Agvloc, seed);
            let r = run(Scenario::PaperHard, &a, None, &mut |_| {});
            let m = r.methods[AGVLOC];
            assert!(
                m.failure.is_none() && m.availability >= 0.99,
                "seed {seed}: {m:?}"
            );
            assert_eq!(r.outages.len(), 2);
            for o in &r.outages {
                assert!(o.back_to_tracking_s <= 2.0, "seed {seed}: {o:?}");
                assert_eq!(o.valid_past_limit, 0);
            }
            assert!(m.nees_median <= 6.0, "seed {seed}: {m:?}");
            // The outliers were refused.
            assert!(r.agvloc_stats.rejected > 0);
            assert!(m.position_max_mm < 30.0, "seed {seed}: {m:?}");
        }
    }

    #[test]
    fn a_method_without_valid_output_fails_loudly_instead_of_scoring_zero() {
        let never = vec![Output {
            t_s: 10.0,
            pose: Vector3::zeros(),
            cov: Matrix3::identity(),
            validity: Validity::Lost,
            truth: Vector3::zeros(),
        }];
        let half: Vec<Output> = (0..100)
            .map(|k| Output {
                t_s: 5.0 + k as f64 * 0.1,
                validity: if k < 50 {
                    Validity::Tracking
                } else {
                    Validity::Lost
                },
                ..never[0]
            })
            .collect();
        let mut outputs: [Vec<Output>; N_METHODS] = Default::default();
        outputs[0] = never;
        outputs[1] = half;
        let m = score(&outputs, 5.0, 15.0);
        assert_eq!(m[0].failure, Some("no valid output"));
        assert!(m[0].position_rmse_mm.is_nan());
        assert!(m[1].failure.is_some() && (m[1].availability - 0.5).abs() < 0.01);
        assert_eq!(m[2].failure, Some("no valid output"));
    }

    #[test]
    fn without_the_target_agvloc_reckons_then_says_lost() {
        let a = agv(&SensorModel::default(), Method::Agvloc, 1);
        let r = run(Scenario::TargetLoss, &a, None, &mut |_| {});
        let d = *r.dead_reckoning().unwrap();
        assert_eq!(d.outage_s, 6.0);
        // The paper's claim: within 10 mm after 5 s without the target.
        assert!(d.max_error_mm <= 10.0 && d.error_at_5s_mm <= 10.0, "{d:?}");
        // Tracking while the last fix is under 1 s old, dead reckoning until it is 5 s old,
        // then lost until the target is back.
        assert!((d.dead_reckoning_s - 4.0).abs() < 0.1, "{d:?}");
        assert!((d.lost_s - 1.0).abs() < 0.1, "{d:?}");
        assert_eq!(d.valid_past_limit, 0);
        assert!(d.back_to_tracking_s <= 2.0, "{d:?}");
        let lost: Vec<_> = r.outputs[AGVLOC]
            .iter()
            .filter(|o| o.validity == Validity::Lost)
            .collect();
        assert!(lost
            .iter()
            .all(|o| !o.validity.is_valid() && o.t_s > 17.9 && o.t_s < 19.1));
    }

    #[test]
    fn static_stations_are_within_the_specs_3_mm() {
        let a = agv(&SensorModel::default(), Method::Agvloc, 1);
        let r = run(Scenario::PaperStatic, &a, Some(4.0), &mut |_| {});
        assert_eq!(r.stations.len(), STATIONS);
        let m = r.methods[AGVLOC];
        assert!(m.position_rmse_mm <= 3.0 && m.yaw_rmse_deg <= 0.02, "{m:?}");
        assert!(r
            .stations
            .iter()
            .all(|s| (4.0..9.5).contains(&s.distance_m)));
    }

    #[test]
    fn rendered_vision_drives_the_same_comparison() {
        // 10 s of the path with vision from rendered frames through the vision library.
        let model = SensorModel {
            vision: crate::sensors::VisionMode::Render,
            ..SensorModel::default()
        };
        let a = agv(&model, Method::Agvloc, 1);
        let r = run(Scenario::PaperKinematic, &a, Some(10.0), &mut |_| {});
        let e = r.methods.map(|m| m.position_rmse_mm);
        let (vision, srcdkf, vlpo, agvloc) = (e[VISION_ONLY], e[SRCDKF], e[PAPER], e[AGVLOC]);
        // Every frame located (25 Hz), and no wild fix.
        assert!(
            (r.methods[0].output_rate_hz - 25.0).abs() < 0.2,
            "{:?}",
            r.methods[0]
        );
        assert!(r.methods[0].position_max_mm < 30.0, "{:?}", r.methods[0]);
        // Near the target (the first 10 s) the paper's filters beat vision alone; agvloc
        // beats them, and stays within a factor of 1.6 of the limit.
        assert!(
            agvloc < 0.6 * vision && agvloc < 0.75 * vlpo.min(srcdkf),
            "{:?}",
            r.methods
        );
        assert!(agvloc < 1.6 * e[LIMIT], "{:?}", r.methods);
    }

    #[test]
    fn the_same_seed_gives_the_same_report() {
        let (a, b) = (kinematic(3), kinematic(3));
        assert_eq!(a.methods, b.methods);
        assert_ne!(a.methods, kinematic(4).methods);
    }
}

#[cfg(test)]
mod long_path_tests {
    use super::*;
    use crate::calibration::{calibrated_agv, calibrated_back_chain, Method, Procedure};
    use crate::longpath;
    use crate::sensors::Event;

    fn chains(seed: u64) -> (Agv, Agv) {
        let model = SensorModel::default();
        let p = Procedure::default();
        (
            calibrated_agv(&model, Method::Agvloc, &p, seed).unwrap(),
            calibrated_back_chain(&model, Method::Agvloc, &p, seed).unwrap(),
        )
    }

    /// Every vision frame of `rec` is of a target its camera really sees in the band: from
    /// the truth and where the rotation centre really is, not from the hand-over rule.
    fn frames_are_of_targets_in_view(rec: &Recording, back: Option<&Agv>, model: &SensorModel) {
        let placed = longpath::placed();
        for e in &rec.events {
            let Reading::Vision { camera, target, .. } = e.reading else {
                continue;
            };
            let mounting = match camera {
                0 => rec.hardware.mounting,
                _ => back.unwrap().hardware.mounting,
            };
            let rc = mounting.to_rotation_centre(&rec.truth_at(e.t_ns));
            let t = placed.iter().find(|p| p.0 == target).unwrap().1;
            let los = rc.fixed_rows::<2>(0) - t.centre_m;
            let alpha = wrap(los[1].atan2(los[0]) - t.normal_rad);
            let d = los.norm();
            assert!(
                (model.range_m.0..=model.range_m.1).contains(&d)
                    && alpha.abs() <= model.max_view_rad,
                "camera {camera} saw target {target} from {d} m, {alpha} rad at {} ns",
                e.t_ns
            );
        }
    }

    #[test]
    fn the_long_path_hands_over_from_target_to_target_and_stays_valid() {
        let (front, _) = chains(1);
        let (rec, end) = hall_recording(Scenario::LongPath, &front, None, None);
        frames_are_of_targets_in_view(&rec, None, &front.model);
        // Every target in turn, each seen, none twice.
        let mut order: Vec<u16> = Vec::new();
        for e in &rec.events {
            if let Reading::Vision { target, .. } = e.reading {
                if order.last() != Some(&target) {
                    order.push(target);
                }
            }
        }
        assert_eq!(order, (1..=7).collect::<Vec<u16>>());
        // The first target is where the platform starts; each turn after it has nothing in
        // view: no frame between the decision and its end.
        assert_eq!(rec.handovers[0].from, None);
        assert_eq!(rec.handovers[0].turn_s, 0.0);
        for h in &rec.handovers[1..] {
            let (a, b) = ((h.t_s * 1e9) as u64, ((h.t_s + h.turn_s) * 1e9) as u64);
            assert!(h.turn_s > 1.0, "{h:?}");
            assert!(!rec
                .events
                .iter()
                .any(|e| matches!(e.reading, Reading::Vision { .. }) && e.t_ns > a && e.t_ns < b));
        }
        let r = run_cameras(Scenario::LongPath, &front, None, None, &mut |_| {});
        assert!((r.duration_s - end).abs() < 1e-9 && end > SETTLE_S + 190.0);
        assert_eq!(r.handovers.len(), 6);
        let a = r.methods[AGVLOC];
        assert!(a.failure.is_none() && a.availability >= 0.99, "{a:?}");
        // Across every hand-over the pose stays valid and within a few millimetres.
        for h in &r.handovers {
            assert_eq!(h.invalid_s, 0.0, "{h:?}");
            assert!(h.max_error_mm < 8.0, "{h:?}");
        }
        // Vision alone is blind while the platform turns: below the 95 % the others reach.
        assert!(r.methods[VISION_ONLY].availability < 0.95);
        assert_eq!(r.methods[LIMIT].failure, Some(LIMIT_NOT_MODELLED));
        assert_eq!(r.cameras, 1);
        assert_eq!(r.agvloc_node.vision_by_camera[1], 0);
    }

    #[test]
    fn two_cameras_are_both_fused_and_either_one_blocked_leaves_the_pose_valid() {
        let (front, back) = chains(2);
        let (rec, _) = hall_recording(Scenario::LongPathBlocked, &front, Some(&back), None);
        frames_are_of_targets_in_view(&rec, Some(&back), &front.model);
        // The back camera never starts a turn while the front one is turning or blocked,
        // unless its own target was about to leave.
        let block = (
            LONG_PATH_BLOCKED_S[0].0 + SETTLE_S,
            LONG_PATH_BLOCKED_S[0].1 + SETTLE_S,
        );
        for h in rec
            .handovers
            .iter()
            .filter(|h| h.camera == 1 && h.from.is_some())
        {
            let front_turning = rec.handovers.iter().any(|f| {
                f.camera == 0 && f.turn_s > 0.0 && h.t_s >= f.t_s && h.t_s < f.t_s + f.turn_s
            });
            let blocked = h.t_s >= block.0 && h.t_s < block.1;
            assert!(!(front_turning || blocked), "{h:?}");
        }
        // One camera and two are compared on the same data: without the back camera every
        // other reading is the same, bit for bit.
        let (alone, _) = hall_recording(Scenario::LongPathBlocked, &front, None, None);
        let not_back = |r: &Recording| -> Vec<Event> {
            r.events
                .iter()
                .filter(|e| !matches!(e.reading, Reading::Vision { camera: 1, .. }))
                .copied()
                .collect()
        };
        assert_eq!(not_back(&rec), alone.events);
        // Each camera is blind in its own outage, and only then.
        for (camera, (a, b)) in [(0u8, LONG_PATH_BLOCKED_S[0]), (1, LONG_PATH_BLOCKED_S[1])] {
            let (a, b) = ((a + SETTLE_S) * 1e9, (b + SETTLE_S) * 1e9);
            let seen = |c: u8| {
                rec.events.iter().any(|e| {
                    matches!(e.reading, Reading::Vision { camera, .. } if camera == c)
                        && (e.t_ns as f64) >= a
                        && (e.t_ns as f64) < b
                })
            };
            assert!(!seen(camera), "camera {camera} saw through its outage");
            assert!(seen(1 - camera), "the other camera was blind too");
        }
        let two = run_cameras(
            Scenario::LongPathBlocked,
            &front,
            Some(&back),
            None,
            &mut |_| {},
        );
        assert_eq!(two.cameras, 2);
        let n = two.agvloc_node;
        assert!(n.vision_used_by_camera.iter().all(|&u| u > 3000), "{n:?}");
        assert_eq!(n.unknown_camera, 0);
        let a = two.methods[AGVLOC];
        assert!(a.failure.is_none() && a.availability > 0.999, "{a:?}");
        assert!(
            two.outages.is_empty(),
            "no outage of the fusion with a camera left"
        );
        assert_eq!(two.camera_blocks.len(), 2);
        for (c, d) in &two.camera_blocks {
            assert!((d.outage_s - 10.0).abs() < 1e-9, "camera {c}: {d:?}");
            assert_eq!(d.lost_s, 0.0, "camera {c}: {d:?}");
            // The back camera waited to turn while the front one was blocked: the fusion
            // never even dead-reckoned.
            assert_eq!(d.dead_reckoning_s, 0.0, "camera {c}: {d:?}");
            assert!(d.max_error_mm < 8.0, "camera {c}: {d:?}");
        }
        // With the front camera alone, its 10 s block is an outage the pose does not survive
        // valid (lost after 5 s): the second camera is what keeps it.
        let one = run_cameras(Scenario::LongPathBlocked, &front, None, None, &mut |_| {});
        assert!(one.methods[AGVLOC].availability < 0.99);
        assert_eq!(one.outages.len(), 1);
        assert!(one.outages[0].lost_s > 4.0);
        // The back camera is not given to the paper's scenarios.
        let paper = run_cameras(
            Scenario::PaperKinematic,
            &front,
            Some(&back),
            Some(5.0),
            &mut |_| {},
        );
        assert_eq!(paper.cameras, 1);
    }

    /// Seed 10's back lens is left 202 ppm off in range by its station calibration (the
    /// simulator knows it: `residuals`): over the long path the fusion's relation between the
    /// chains finds it, and the front lens's, within their σ, and two cameras then do better
    /// than with the calibrations taken at their word.
    #[test]
    fn the_fusion_finds_what_the_back_chains_calibration_left() {
        use crate::calibration::residuals;
        use agvloc_fusion::relation::DEFAULT_PRIOR_SD;
        let (front, back) = chains(10);
        let run = |relation| {
            run_cameras_with(
                Scenario::LongPath,
                &front,
                Some(&back),
                relation,
                None,
                &mut |_| {},
            )
        };
        let learnt = run(DEFAULT_PRIOR_SD);
        let r = learnt.agvloc_relation.expect("two cameras: a relation");
        assert!(r.pairs > 3000 && r.rejected < r.pairs / 100, "{r:?}");
        let left = [residuals(&front).0, residuals(&back).0];
        assert!(left[1] > 150e-6, "the back lens as simulated: {left:?}");
        for c in 0..2 {
            let (got, sd) = r.range_scale[c];
            assert!(sd < 60e-6, "{r:?}");
            assert!(
                (got - left[c]).abs() < 2.5 * sd,
                "camera {c}: {got} against {left:?} ± {sd}"
            );
        }
        let word = run([0.0, 0.0]);
        assert!(word.agvloc_relation.is_none());
        let rmse = |r: &Report| r.methods[AGVLOC].position_rmse_mm;
        assert!(
            rmse(&learnt) < rmse(&word) - 0.05,
            "{} {}",
            rmse(&learnt),
            rmse(&word)
        );
    }
}
