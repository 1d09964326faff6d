//! `agvloc sim`'s engine: a scenario of the simulated hall, its sensors, and four estimators
//! run on the same data, each scored against the ground truth.
//!
//! - `vision_only`: every camera frame's pose, carried to the control centre, scored at its
//!   exposure time (what vision alone measures, before any latency).
//! - `srcdkf`: the paper's SR-CDKF alone on raw vision at 5 Hz, 0.2 s late
//!   ([`agvloc_fusion::paper`]).
//! - `vlpo_srcdkf`: the paper's method: the same with VLPO over the last 10 frames.
//! - `agvloc`: the [`Estimator`]: every frame at the full camera rate (the fast pipeline: 20 ms
//!   from exposure to pose, USB3 transfer included), applied at its exposure time; IMU-rate
//!   prediction and output; the IMU bias learnt at standstill; the covariance vision reports.
//!
//! Each estimator's output is scored at the time it describes, from the end of the scenario's
//! settling time on. Everything is a function of the seed.

use crate::calibration::{hall_target, station, Agv};
use crate::sensors::{simulate_with, Reading, Recording};
use crate::world::Trajectory;
use agvloc_fusion::estimator::{EstimatorConfig, Validity};
use agvloc_fusion::kinematics::{solve, OdometryConfig, Twist};
use agvloc_fusion::mounting::Mounting;
use agvloc_fusion::node::{FusionCore, Message, NodeConfig, VisionCorrelation};
use agvloc_fusion::paper::{PaperConfig, PaperFusion};
use agvloc_fusion::sr_cdkf::wrap;
use nalgebra::{Matrix3, Vector2, Vector3};
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardUniform};
use std::fmt;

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
}

impl Scenario {
    /// All scenarios, by name.
    pub const ALL: [(&'static str, Scenario); 3] = [
        ("paper-kinematic", Scenario::PaperKinematic),
        ("paper-static", Scenario::PaperStatic),
        ("target-loss", Scenario::TargetLoss),
    ];

    /// Its name.
    pub fn name(self) -> &'static str {
        Self::ALL
            .iter()
            .find(|(_, s)| *s == self)
            .map_or("?", |(n, _)| n)
    }
}

impl std::str::FromStr for Scenario {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .iter()
            .find(|(n, _)| *n == s)
            .map(|(_, v)| *v)
            .ok_or_else(|| {
                let names: Vec<_> = Self::ALL.iter().map(|(n, _)| *n).collect();
                format!("unknown scenario `{s}` (one of: {})", names.join(", "))
            })
    }
}

impl fmt::Display for Scenario {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Standstill before the paths start, s.
pub const SETTLE_S: f64 = 5.0;
/// The target-loss scenario's outage, path time, s (backing along the curve).
pub const OUTAGE_PATH_S: (f64, f64) = (8.0, 14.0);
/// The same outage in simulation time, s.
const OUTAGE_S: (f64, f64) = (OUTAGE_PATH_S.0 + SETTLE_S, OUTAGE_PATH_S.1 + SETTLE_S);
/// Time at each static station, s (after the settling), and the part averaged, s.
pub const STATION_S: (f64, f64) = (10.0, 8.0);
/// Stations of the static scenario (the paper's Table 1).
pub const STATIONS: usize = 20;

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
}

/// The estimators, in table order.
pub const METHODS: [&str; 4] = ["vision_only", "srcdkf", "vlpo_srcdkf", "agvloc"];

/// Scores of one estimator.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Metrics {
    /// RMS position error, mm.
    pub position_rmse_mm: f64,
    /// Largest position error, mm.
    pub position_max_mm: f64,
    /// RMS yaw error, degrees.
    pub yaw_rmse_deg: f64,
    /// Outputs per second.
    pub output_rate_hz: f64,
    /// Outputs scored.
    pub scored: usize,
}

fn metrics(outputs: &[&Output], duration_s: f64) -> Metrics {
    let n = outputs.len();
    if n == 0 {
        return Metrics::default();
    }
    let p2 = outputs
        .iter()
        .map(|o| o.position_error_m().powi(2))
        .sum::<f64>();
    let y2 = outputs
        .iter()
        .map(|o| o.yaw_error_rad().powi(2))
        .sum::<f64>();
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
}

/// One static station.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Station {
    /// The true control-centre pose.
    pub truth: Vector3<f64>,
    /// Camera–target distance, m.
    pub distance_m: f64,
    /// Error of the mean pose per method (position mm, yaw degrees), in [`METHODS`] order.
    pub errors: [(f64, f64); 4],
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
    pub methods: [Metrics; 4],
    /// Target-loss behaviour (the target-loss scenario).
    pub dead_reckoning: Option<DeadReckoning>,
    /// Stations (the static scenario).
    pub stations: Vec<Station>,
    /// All outputs per method (the kinematic scenarios), for plots.
    pub outputs: [Vec<Output>; 4],
    /// The truth every 0.1 s, for plots.
    pub truth: Vec<(f64, Vector3<f64>)>,
    /// The simulated AGV: its hardware and its calibration.
    pub agv: Agv,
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
    /// How agvloc's node takes vision's correlation in time (as measured at standstill: here
    /// the sensor model's vibration share and time constant).
    pub agvloc_vision_correlation: VisionCorrelation,
}

impl Pipelines {
    /// The pipelines for an AGV with the sensors of `model`.
    pub fn for_model(model: &crate::sensors::SensorModel) -> Self {
        Self {
            agvloc_vision_correlation: VisionCorrelation {
                share: 1.0 - model.vision_white_fraction,
                tau_s: model.vibration_tau_s,
            },
            ..Self::default()
        }
    }

    /// agvloc's fusion node as the simulator runs it on a recording whose calibration puts
    /// the rotation centre at `mounting`: the estimator's defaults, a pose for every odometry
    /// or IMU message, vision weighed for its correlation.
    pub fn agvloc_node(&self, mounting: Mounting) -> NodeConfig {
        NodeConfig {
            estimator: EstimatorConfig::default(),
            mounting,
            output_period_ns: 0,
            vision_extra_cov: nalgebra::Matrix3::zeros(),
            vision_correlation: self.agvloc_vision_correlation,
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
        }
    }
}

#[derive(Debug, Clone, Copy)]
enum Msg {
    Twist(Twist),
    Yaw(f64),
    Vision(Vector3<f64>, Matrix3<f64>),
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
    let late = |t: u64, s: f64| t + (s * NS).round() as u64;
    for e in &rec.events {
        match e.reading {
            Reading::Wheels {
                steer_rad,
                speed_mps,
            } => {
                let o = solve(&rec.geometry, steer_rad, speed_mps, &odo);
                out.push((late(e.t_ns, p.odometry_s), e.t_ns, Msg::Twist(o.twist)));
            }
            Reading::YawRate(w) => out.push((late(e.t_ns, p.imu_s), e.t_ns, Msg::Yaw(w))),
            Reading::Vision { frame, pose, cov } => {
                let (every, latency) = vision.unwrap_or((1, p.agvloc_vision_s));
                if frame % every.max(1) == 0 {
                    let (x, c) = if control_centre {
                        rec.mounting.to_control_centre(&pose, &cov)
                    } else {
                        (pose, cov)
                    };
                    out.push((late(e.t_ns, latency), e.t_ns, Msg::Vision(x, c)));
                }
            }
            Reading::Platform(_) => {}
        }
    }
    // Stable: simultaneous arrivals keep event order.
    out.sort_by_key(|m| m.0);
    out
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

/// Runs the four estimators over a recording.
pub fn run_methods(rec: &Recording, pipelines: &Pipelines) -> [Vec<Output>; 4] {
    let mut vision_only = Vec::new();
    for e in &rec.events {
        if let Reading::Vision { pose, cov, .. } = e.reading {
            let (cc, c) = rec.mounting.to_control_centre(&pose, &cov);
            vision_only.push(output(rec, e.t_ns, cc, c, Validity::Tracking));
        }
    }
    let paper = |use_vlpo: bool| {
        let mut f = PaperFusion::new(PaperConfig {
            use_vlpo,
            ..PaperConfig::default()
        });
        let mut outs = Vec::new();
        for (_, t, m) in arrivals(rec, Some(pipelines.paper_vision), pipelines, true) {
            match m {
                Msg::Twist(tw) => {
                    if let Ok(Some((x, c))) = f.on_odometry(t, tw) {
                        outs.push(output(rec, t, x, c, Validity::Tracking));
                    }
                }
                Msg::Yaw(w) => f.on_yaw_rate(t, w),
                Msg::Vision(x, c) => f.on_vision(t, x, c),
            }
        }
        outs
    };
    let mut node = FusionCore::new(pipelines.agvloc_node(rec.mounting));
    let mut agvloc = Vec::new();
    for (_, t_ns, m) in arrivals(rec, None, pipelines, false) {
        let is_imu = matches!(m, Msg::Yaw(_));
        let message = match m {
            Msg::Twist(twist) => Message::Twist { t_ns, twist },
            Msg::Yaw(omega_radps) => Message::YawRate { t_ns, omega_radps },
            Msg::Vision(pose, cov) => Message::Vision { t_ns, pose, cov },
        };
        // Output at the IMU's rate, scored at the time it describes.
        if let Ok(Some(e)) = node.push(message) {
            if is_imu {
                agvloc.push(output(rec, e.t_ns, e.pose, e.cov, e.validity));
            }
        }
    }
    [vision_only, paper(false), paper(true), agvloc]
}

/// Each estimator's metrics over its valid outputs from `from_s` to `to_s` (what
/// [`run`] reports).
pub fn score(outputs: &[Vec<Output>; 4], from_s: f64, to_s: f64) -> [Metrics; 4] {
    std::array::from_fn(|i| {
        let scored: Vec<&Output> = outputs[i]
            .iter()
            .filter(|o| o.t_s >= from_s && o.t_s <= to_s && o.validity.is_valid())
            .collect();
        metrics(&scored, to_s - from_s)
    })
}

/// The simulated sensors of a kinematic scenario on `agv` (the static one is taken as
/// paper-kinematic), and its end, s.
pub fn kinematic_recording(
    scenario: Scenario,
    agv: &Agv,
    duration_s: Option<f64>,
) -> (Recording, f64) {
    let path = Trajectory::paper_fig15().delayed(SETTLE_S);
    let end = duration_s.map_or(path.duration_s(), |d| d + SETTLE_S);
    let occlusions = if scenario == Scenario::TargetLoss {
        vec![OUTAGE_S]
    } else {
        Vec::new()
    };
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

/// Runs a scenario on a calibrated AGV ([`crate::calibration::calibrated_agv`]). `duration_s`
/// shortens (or lengthens, standing still) the kinematic scenarios' path; `progress` is told
/// the fraction done.
pub fn run(
    scenario: Scenario,
    agv: &Agv,
    duration_s: Option<f64>,
    progress: &mut dyn FnMut(f64),
) -> Report {
    let pipelines = Pipelines::for_model(&agv.model);
    let seed = agv.seed;
    match scenario {
        Scenario::PaperKinematic | Scenario::TargetLoss => {
            progress(0.0);
            let (rec, end) = kinematic_recording(scenario, agv, duration_s);
            progress(0.4);
            let outputs = run_methods(&rec, &pipelines);
            progress(1.0);
            let dead_reckoning =
                (scenario == Scenario::TargetLoss).then(|| dead_reckoning(&outputs[3], OUTAGE_S));
            Report {
                scenario,
                seed,
                duration_s: end,
                methods: score(&outputs, SETTLE_S, end),
                dead_reckoning,
                stations: Vec::new(),
                truth: rec
                    .truth
                    .iter()
                    .step_by(100)
                    .map(|s| (s.t_s, s.pose))
                    .collect(),
                outputs,
                agv: agv.clone(),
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
                let outputs = run_methods(&rec, &pipelines);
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
                }
            });
            Report {
                scenario,
                seed,
                duration_s: end * STATIONS as f64,
                methods,
                dead_reckoning: None,
                stations,
                outputs: Default::default(),
                truth: Vec::new(),
                agv: agv.clone(),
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
        for seed in 1..=3 {
            let r = kinematic(seed);
            let [vision, srcdkf, vlpo, agvloc] = r.methods.map(|m| m.position_rmse_mm);
            // The paper: VLPO + SR-CDKF improves on SR-CDKF alone, which improves on vision.
            assert!(
                vlpo < srcdkf && srcdkf < vision,
                "seed {seed}: {:?}",
                r.methods
            );
            // agvloc: better than the paper's method on the same data, at 60 Hz.
            assert!(agvloc < 0.75 * vlpo, "seed {seed}: {agvloc} vs {vlpo}");
            assert!(r.methods[3].output_rate_hz > 59.0);
            assert!((r.methods[2].output_rate_hz - 10.0).abs() < 0.1);
            // Calibrated by agvloc's procedure, at most half.
            assert!(agvloc <= 0.5 * vlpo, "seed {seed}: {agvloc} vs {vlpo}");
        }
    }

    #[test]
    fn without_the_target_agvloc_reckons_then_says_lost() {
        let a = agv(&SensorModel::default(), Method::Agvloc, 1);
        let r = run(Scenario::TargetLoss, &a, None, &mut |_| {});
        let d = r.dead_reckoning.unwrap();
        assert_eq!(d.outage_s, 6.0);
        // The paper's claim: within 10 mm after 5 s without the target.
        assert!(d.max_error_mm <= 10.0 && d.error_at_5s_mm <= 10.0, "{d:?}");
        // Tracking while the last fix is under 1 s old, dead reckoning until it is 5 s old,
        // then lost until the target is back.
        assert!((d.dead_reckoning_s - 4.0).abs() < 0.1, "{d:?}");
        assert!((d.lost_s - 1.0).abs() < 0.1, "{d:?}");
        assert_eq!(d.valid_past_limit, 0);
        let lost: Vec<_> = r.outputs[3]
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
        let m = r.methods[3];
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
        let [vision, srcdkf, vlpo, agvloc] = r.methods.map(|m| m.position_rmse_mm);
        // Every frame located (25 Hz), and no wild fix.
        assert!(
            (r.methods[0].output_rate_hz - 25.0).abs() < 0.2,
            "{:?}",
            r.methods[0]
        );
        assert!(r.methods[0].position_max_mm < 30.0, "{:?}", r.methods[0]);
        // Near the target (the first 10 s), vision alone beats the paper's filters (their
        // fixed 2 mm R and one-telegram lag); agvloc beats all.
        assert!(
            agvloc < 0.6 * vision && agvloc < 0.5 * vlpo.min(srcdkf),
            "{:?}",
            r.methods
        );
    }

    #[test]
    fn the_same_seed_gives_the_same_report() {
        let (a, b) = (kinematic(3), kinematic(3));
        assert_eq!(a.methods, b.methods);
        assert_ne!(a.methods, kinematic(4).methods);
    }
}
