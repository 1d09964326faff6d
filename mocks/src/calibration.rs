//! The calibration procedure, simulated: before an AGV goes to work, it is driven to stations in
//! front of the target; at each it stands while vision is averaged and the laser tracker
//! measures the ball seat at its control centre and one at its front (the paper's Fig. 8 and
//! Fig. 13). agvloc's control-centre calibration ([`agvloc_fusion::calibration`]) then fits
//! what the system believes. Everything the estimators later see is measured through that
//! belief, so the calibration residual is an outcome of the procedure, not an assumption.
//!
//! Values (docs/accuracy.md):
//! - 12 stations of 10 s, the last 8 s averaged (an assumption: about half an hour of work; the
//!   paper says "several destinations").
//! - Laser tracker: 30 µm σ per coordinate (Leica AT901, the paper's tracker: MPE
//!   ±(15 µm + 6 µm/m), ≈ 60 µm at 8 m, taken as 2σ); yaw from two seats 2.5 m apart.

use crate::sensors::{simulate_with, Belief, Hardware, Reading, Recording, SensorModel, Target};
use crate::world::Trajectory;
use agvloc_fusion::calibration::{
    control_centre, vibration, CalibrationError, ControlCentreFit, ControlFit, ControlStation,
    VibrationFit, VisionSample,
};
use agvloc_fusion::mounting::Mounting;
use agvloc_fusion::sr_cdkf::wrap;
use nalgebra::{Matrix2, Vector2, Vector3};
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal, StandardUniform};

/// How the simulated AGV is calibrated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Method {
    /// agvloc's control-centre calibration: offset, yaw offset, range scale and bearing.
    #[default]
    Agvloc,
    /// The paper's Eq. 9 (the offset), with the yaw offset from the same stations.
    Paper,
    /// No calibration needed: the hardware is exactly as drawn and the lens as calibrated in
    /// the lab. What the estimators reach when vision has no bias.
    Ideal,
}

named_variants!(
    Method,
    "calibration method",
    [("agvloc", Agvloc), ("paper", Paper), ("ideal", Ideal)]
);

/// The procedure's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Procedure {
    /// Stations.
    pub stations: usize,
    /// Seconds standing at each, and the last part averaged, s.
    pub station_s: (f64, f64),
    /// Laser tracker σ per coordinate, m.
    pub tracker_sd_m: f64,
    /// Distance between the two ball seats on the AGV, m.
    pub seat_baseline_m: f64,
}

impl Default for Procedure {
    fn default() -> Self {
        Self {
            stations: 12,
            station_s: (10.0, 8.0),
            tracker_sd_m: 30e-6,
            seat_baseline_m: 2.5,
        }
    }
}

/// A simulated AGV: its hardware, the sensor model it was drawn from, and what the system
/// believes after calibration.
#[derive(Debug, Clone)]
pub struct Agv {
    /// The sensor model (for [`Method::Ideal`] without hardware errors).
    pub model: SensorModel,
    /// The hardware as built.
    pub hardware: Hardware,
    /// What the system believes.
    pub belief: Belief,
    /// How it was calibrated.
    pub method: Method,
    /// The control-centre fit (not for [`Method::Ideal`]).
    pub fit: Option<ControlCentreFit>,
    /// The stations it was fitted to, as measured (empty for [`Method::Ideal`]).
    pub stations: Vec<ControlStation>,
    /// The noise of whatever runs next on this AGV (continues the hardware's draws).
    pub rng: ChaCha8Rng,
    /// Vision's vibration as `calibrate vibration` measures it from a standstill recording
    /// (the fusion node's `--vision-correlation` and `--vision-vibration-mm/-deg`), or the
    /// error if the fit failed.
    pub vibration: Result<VibrationFit, CalibrationError>,
    /// The seed it was drawn from.
    pub seed: u64,
    /// Where the drawings put its rotation centre.
    pub drawn: Mounting,
}

/// Where agvloc's simulated AGV carries its rotation centre according to the drawings.
pub fn drawn_mounting() -> Mounting {
    Mounting::forward(Trajectory::paper_fig15().camera_forward_m)
}

/// The target of the simulated hall: at the origin, facing +x.
pub fn hall_target() -> Target {
    Target {
        centre_m: Vector2::zeros(),
        normal_rad: 0.0,
    }
}

/// A static station: the camera 4–9.5 m from the target, within ±40° of its normal, the AGV
/// turned up to ±30° from facing it. Returns the control centre's pose and the distance.
pub fn station(u: &mut dyn FnMut() -> f64) -> (Vector3<f64>, f64) {
    station_for(u, &drawn_mounting())
}

/// [`station`] for a camera the drawings put at `drawn`: a camera behind the control centre
/// (the back one) sees the target with the AGV's back turned to it.
pub fn station_for(u: &mut dyn FnMut() -> f64, drawn: &Mounting) -> (Vector3<f64>, f64) {
    let d = 4.0 + 5.5 * u();
    let bearing = (u() * 2.0 - 1.0) * 40f64.to_radians();
    let facing = facing(drawn);
    let yaw = facing + bearing + (u() * 2.0 - 1.0) * 30f64.to_radians();
    let mut pose = agv_seeing(d, bearing, yaw, drawn);
    pose[2] = wrap(pose[2]);
    (pose, d)
}

/// The AGV's yaw for a camera at `drawn` to see the hall's target along its normal: facing it
/// (π) with the front camera, its back turned to it (0) with the back one.
fn facing(drawn: &Mounting) -> f64 {
    if drawn.rotation_centre_body_m[0] < 0.0 {
        0.0
    } else {
        std::f64::consts::PI
    }
}

/// The control centre's pose `[x, y, yaw]` (yaw as given) of an AGV at `yaw` whose camera, where
/// the drawings put it (`drawn`), is `d` m from the hall's target at `bearing` off its normal.
fn agv_seeing(d: f64, bearing: f64, yaw: f64, drawn: &Mounting) -> Vector3<f64> {
    let forward = drawn.rotation_centre_body_m[0];
    let cam = Vector2::new(d * bearing.cos(), d * bearing.sin());
    Vector3::new(
        cam[0] - forward * yaw.cos(),
        cam[1] - forward * yaw.sin(),
        yaw,
    )
}

/// The mean rotation-centre pose vision reported from `from_s` on (yaw by circular mean), and
/// the mean of the position covariance it reported.
pub fn mean_vision(rec: &Recording, from_s: f64) -> Option<(Vector3<f64>, Matrix2<f64>)> {
    let from_ns = (from_s * 1e9) as u64;
    let (mut sum, mut s, mut c, mut n) = (Vector2::zeros(), 0.0, 0.0, 0usize);
    let mut cov_sum = Matrix2::zeros();
    for e in &rec.events {
        if let Reading::Vision { pose, cov, .. } = e.reading {
            if e.t_ns >= from_ns {
                sum += pose.fixed_rows::<2>(0);
                cov_sum += cov.fixed_view::<2, 2>(0, 0);
                s += pose[2].sin();
                c += pose[2].cos();
                n += 1;
            }
        }
    }
    (n > 0).then(|| {
        let m = sum / n as f64;
        (
            Vector3::new(m[0], m[1], f64::atan2(s, c)),
            cov_sum / n as f64,
        )
    })
}

/// Draws the AGV of `seed` and calibrates it by `method`.
pub fn calibrated_agv(
    model: &SensorModel,
    method: Method,
    procedure: &Procedure,
    seed: u64,
) -> Result<Agv, CalibrationError> {
    calibrated_chain(model, method, procedure, seed, &drawn_mounting())
}

/// Where the back camera's rotation centre sits according to the drawings: as far behind the
/// control centre as the front one is ahead of it (the rear of the 5.66 m AGV).
pub fn drawn_back_mounting() -> Mounting {
    Mounting::forward(-drawn_mounting().rotation_centre_body_m[0])
}

/// What the back camera's chain is drawn and calibrated from: the AGV's seed with this mixed
/// in (its lens, mount and platform are other parts than the front's).
pub const BACK_SEED: u64 = 0x4241_434b_4341_4d31;

/// The back camera's chain of the AGV of `seed`, calibrated by the same station procedure as
/// the front one (the AGV's back turned to the target): its own lens residuals, rotation centre
/// and platform zero, fitted from its own stations, and its own vibration measurement. Only its
/// camera fields count; the odometry and IMU are the front chain's [`Agv`]'s.
pub fn calibrated_back_chain(
    model: &SensorModel,
    method: Method,
    procedure: &Procedure,
    seed: u64,
) -> Result<Agv, CalibrationError> {
    calibrated_chain(
        model,
        method,
        procedure,
        seed ^ BACK_SEED,
        &drawn_back_mounting(),
    )
}

/// Draws a camera chain of `seed` that the drawings put at `drawn` and calibrates it by
/// `method`.
pub fn calibrated_chain(
    model: &SensorModel,
    method: Method,
    procedure: &Procedure,
    seed: u64,
    drawn: &Mounting,
) -> Result<Agv, CalibrationError> {
    let drawn = *drawn;
    let mut model = *model;
    if method == Method::Ideal {
        model.focal_rel_sd = 0.0;
        model.principal_point_sd_px = 0.0;
        model.mounting_sd_m = 0.0;
        model.platform_zero_sd_rad = 0.0;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let hardware = Hardware::draw(&model, &drawn, &mut rng);
    let nominal = Belief::nominal(&drawn);
    let (fit, stations) = match method {
        Method::Ideal => (None, Vec::new()),
        Method::Agvloc | Method::Paper => {
            let stations = measure_stations(&model, &hardware, &nominal, procedure, seed);
            let how = if method == Method::Agvloc {
                ControlFit::Full
            } else {
                ControlFit::Offset
            };
            (Some(control_centre(&stations, how)?), stations)
        }
    };
    let belief = match &fit {
        None => nominal,
        Some(f) => Belief {
            mounting: f.mounting,
            vision: agvloc_fusion::vision::Calibration {
                yaw_offset_rad: f.yaw_offset_rad,
                correction: f.correction,
                ..nominal.vision
            },
        },
    };
    let vibration = measure_vibration(&model, &hardware, &belief, seed, &drawn);
    Ok(Agv {
        drawn,
        model,
        hardware,
        belief,
        method,
        fit,
        stations,
        rng,
        seed,
        vibration,
    })
}

/// Seconds of the standstill recording `calibrate vibration` is run on, and the camera's
/// distance from the target during it, m (docs/fusion.md: 90 s at a station).
pub const VIBRATION_STANDSTILL: (f64, f64) = (90.0, 6.0);

/// The integrator's vibration measurement, simulated: the AGV stands 6 m in front of the
/// target for 90 s and `calibrate vibration`'s fit runs on what vision reported. Its own noise
/// stream; the fit sees only vision's output, never the model's values.
pub fn measure_vibration(
    model: &SensorModel,
    hardware: &Hardware,
    belief: &Belief,
    seed: u64,
    drawn: &Mounting,
) -> Result<VibrationFit, CalibrationError> {
    let (duration, d) = VIBRATION_STANDSTILL;
    let facing = facing(drawn);
    let pose = agv_seeing(d, 0.0, facing, drawn);
    let tr = Trajectory::standing(pose, duration, drawn.rotation_centre_body_m[0]);
    let mut noise = ChaCha8Rng::seed_from_u64(seed ^ 0x5649_4252_4154_494f);
    let rec = simulate_with(
        &tr,
        &hall_target(),
        &[],
        duration,
        model,
        hardware,
        belief,
        &mut noise,
    );
    let samples: Vec<VisionSample> = rec
        .events
        .iter()
        .filter_map(|e| match e.reading {
            Reading::Vision { pose, cov, .. } => Some(VisionSample {
                t_s: e.t_ns as f64 * 1e-9,
                pose,
                cov,
            }),
            _ => None,
        })
        .collect();
    vibration(&samples)
}

/// The stations of the procedure, measured with the uncalibrated system.
pub fn measure_stations(
    model: &SensorModel,
    hardware: &Hardware,
    nominal: &Belief,
    procedure: &Procedure,
    seed: u64,
) -> Vec<ControlStation> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x4341_4c49_4252_4154);
    let mut out = Vec::with_capacity(procedure.stations);
    for k in 0..procedure.stations {
        let (truth, _) = station_for(&mut || StandardUniform.sample(&mut rng), &nominal.mounting);
        let end = procedure.station_s.0;
        let tr = Trajectory::standing(truth, end, nominal.mounting.rotation_centre_body_m[0]);
        let mut noise = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(31).wrapping_add(k as u64));
        let rec = simulate_with(
            &tr,
            &hall_target(),
            &[],
            end,
            model,
            hardware,
            nominal,
            &mut noise,
        );
        let Some((v, cov)) = mean_vision(&rec, end - procedure.station_s.1) else {
            continue;
        };
        let mut n = || -> f64 { StandardNormal.sample(&mut rng) };
        let sd = procedure.tracker_sd_m;
        let truth_m = truth.fixed_rows::<2>(0) + Vector2::new(n(), n()) * sd;
        let truth_yaw = truth[2] + n() * sd * 2f64.sqrt() / procedure.seat_baseline_m;
        out.push(ControlStation {
            rotation_centre_m: v.fixed_rows::<2>(0).into_owned(),
            yaw_rad: v[2],
            target_m: hall_target().centre_m,
            truth_m,
            truth_yaw_rad: Some(truth_yaw),
            cov_m2: Some(cov),
        });
    }
    out
}

/// What the calibration left, to first order in the modelled vision: the relative range error,
/// the bearing error (rad), the rotation centre's misplacement (m) and the yaw error (rad).
pub fn residuals(agv: &Agv) -> (f64, f64, f64, f64) {
    let h = &agv.hardware;
    let c = &agv.belief.vision;
    (
        (1.0 + h.focal_err) * c.correction.range_scale - 1.0,
        h.pp_err + c.correction.bearing_offset_rad,
        (agv.belief.mounting.rotation_centre_body_m - h.mounting.rotation_centre_body_m).norm(),
        wrap(h.platform_zero_rad + h.pp_err - c.yaw_offset_rad),
    )
}

/// The calibrated system's bias over the working area, to first order in the modelled
/// vision: the error of the control centre it computes from bias-only vision, at AGV poses
/// with the camera 4–9.5 m from the target (0.5 m steps), within ±40° of its normal (10°
/// steps), the AGV turned −30°..30° from facing it (15° steps). RMS and largest, m.
pub fn working_bias(agv: &Agv) -> (f64, f64) {
    let target = hall_target().centre_m;
    let (mut sum2, mut max, mut n) = (0.0, 0.0f64, 0usize);
    for i in 0..12 {
        let d = 4.0 + 0.5 * i as f64;
        for j in -4..=4 {
            let bearing = (10.0 * j as f64).to_radians();
            for k in -2..=2 {
                let facing = facing(&agv.drawn);
                let yaw = facing + bearing + (15.0 * k as f64).to_radians();
                let truth = agv_seeing(d, bearing, yaw, &agv.drawn);
                let rc = agv.hardware.mounting.to_rotation_centre(&truth);
                let los = rc.fixed_rows::<2>(0) - target;
                let (bias, yaw_bias) = agv.hardware.vision_bias(&los);
                let seen = Vector3::new(
                    rc[0] + bias[0],
                    rc[1] + bias[1],
                    yaw + yaw_bias + agv.hardware.platform_zero_rad
                        - agv.belief.vision.yaw_offset_rad,
                );
                let zero = nalgebra::Matrix3::zeros();
                let (v, _) = agv.belief.vision.correction.apply(&seen, &zero, &target);
                let (cc, _) = agv.belief.mounting.to_control_centre(&v, &zero);
                let e = (cc - truth).fixed_rows::<2>(0).norm();
                sum2 += e * e;
                max = max.max(e);
                n += 1;
            }
        }
    }
    ((sum2 / n as f64).sqrt(), max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_procedure_measures_what_the_hardware_hides() {
        let model = SensorModel::default();
        let procedure = Procedure::default();
        for seed in 1..=4 {
            let agv = calibrated_agv(&model, Method::Agvloc, &procedure, seed).unwrap();
            let h = agv.hardware;
            // Uncalibrated, the drawings' 5 mm (σ) and the lens's bias are all there.
            let raw = Agv {
                belief: Belief::nominal(&agv.drawn),
                ..agv.clone()
            };
            let (raw_rms, _) = working_bias(&raw);
            let (rms, max) = working_bias(&agv);
            assert!(raw_rms > 1e-3, "seed {seed}: {raw_rms}");
            // Calibrated: the bias left over the working area is a fraction of a millimetre.
            assert!(rms < 0.5e-3 && max < 1.2e-3, "seed {seed}: {rms} {max}");
            let (range, _, _, yaw) = residuals(&agv);
            assert!(
                range.abs() < 1e-4 && range.abs() < h.focal_err.abs().max(5e-5),
                "seed {seed}: {range} (was {})",
                h.focal_err
            );
            assert!(
                yaw.abs() < 2e-5,
                "seed {seed}: {yaw} (was {})",
                h.platform_zero_rad
            );
            assert_eq!(agv.fit.as_ref().unwrap().residuals_m.len(), 12);
            // The paper's Eq. 9 cannot take the lens's bias out: the same AGV keeps more of it.
            let p = calibrated_agv(&model, Method::Paper, &procedure, seed).unwrap();
            assert_eq!(p.hardware, h);
            assert!((residuals(&p).0 - h.focal_err).abs() < 1e-15);
        }
    }

    #[test]
    fn the_simulated_vibration_is_measured_at_standstill() {
        // 120 s standing 6 m from the target: the fit finds the sensor model's vibration
        // (half the variance, τ 0.1 s), and no spread beyond the covariance it reports.
        let model = SensorModel::default();
        let agv = calibrated_agv(&model, Method::Ideal, &Procedure::default(), 3).unwrap();
        let start = Vector3::new(6.0 + 2.83, 0.0, std::f64::consts::PI);
        let tr = Trajectory::standing(start, 120.0, 2.83);
        let mut rng = agv.rng.clone();
        let rec = simulate_with(
            &tr,
            &hall_target(),
            &[],
            120.0,
            &agv.model,
            &agv.hardware,
            &agv.belief,
            &mut rng,
        );
        let samples: Vec<_> = rec
            .events
            .iter()
            .filter_map(|e| match e.reading {
                Reading::Vision { pose, cov, .. } => {
                    Some(agvloc_fusion::calibration::VisionSample {
                        t_s: e.t_ns as f64 * 1e-9,
                        pose,
                        cov,
                    })
                }
                _ => None,
            })
            .collect();
        let f = agvloc_fusion::calibration::vibration(&samples).unwrap();
        let c = f.correlation;
        assert!((c.share - 0.5).abs() < 0.1, "{f:?}");
        assert!((c.tau_s - model.vibration_tau_s).abs() < 0.03, "{f:?}");
        assert!(f.extra_sd[0] < 0.3 * f.reported_sd[0], "{f:?}");
    }

    #[test]
    fn ideal_hardware_needs_no_calibration() {
        let agv = calibrated_agv(
            &SensorModel::default(),
            Method::Ideal,
            &Procedure::default(),
            4,
        )
        .unwrap();
        assert_eq!(residuals(&agv), (0.0, 0.0, 0.0, 0.0));
        assert!(agv.fit.is_none());
        for (n, m) in Method::ALL {
            assert_eq!(m.name(), n);
        }
    }
}
