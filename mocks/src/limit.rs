//! The `limit` row of `agvloc sim`: a reference for the best estimate the simulated sensors
//! allow, so that agvloc's ratio to it says how close it comes.
//!
//! It is a Kalman filter (extended, on the pose's nonlinear motion) that is told everything
//! the simulator knows and a field estimator cannot:
//!
//! - **the hardware as built**: every wheel's scale error, the tyres' common scale, every
//!   steering offset and the gyro's turn-on bias are taken off the readings exactly;
//! - **the noise models**: each wheel's true speed and steering noise give the twist's
//!   covariance; the gyro's noise density; the mount's vibration as three states (the exact
//!   first-order Gauss–Markov processes of the simulator, with their true share and time
//!   constant) and the gyro's in-run bias walk as a fourth;
//! - **time**: every measurement is taken at the moment it was made — a frame at its exposure
//!   with no transport or processing delay, a telegram's mean speed over the interval it was
//!   counted in while that interval happens, the PLC clock's offset and drift taken off.
//!
//! With the hardware's constant errors removed, what is left is the sensors' random noise,
//! which this filter models as white or Gauss–Markov processes (a telegram's twist error,
//! constant over its 0.1 s, is spread as white noise over it, as in agvloc). It is a
//! reference, not a strict bound: near-optimal for those models and given more than the data,
//! but the data leaves the models where the path re-steers the wheels within one telegram (an
//! odometry error no noise model has) and where `paper-hard`'s outliers, exposure jitter and
//! PLC jitter are (it knows their statistics only through its gate); its NEES (3.6–5.0 median,
//! 2.37 consistent) shows it over-confident there. `docs/accuracy.md` reports where agvloc
//! beats it. It shares with every other row the calibration of the camera and the mounting,
//! starts like agvloc from three frames that agree, and gates vision like agvloc.

use crate::sensors::{Reading, Recording, SensorModel, Target};
use crate::sim::Output;
use agvloc_fusion::estimator::Validity;
use agvloc_fusion::kinematics::{solve, OdometryConfig, Twist};
use agvloc_fusion::sr_cdkf::wrap;
use nalgebra::{Matrix2, Matrix3, SMatrix, SVector, Vector2, Vector3};

type State = SVector<f64, 7>;
type Cov = SMatrix<f64, 7, 7>;

/// The χ² gate on vision (3 dof, 99.9 %): the limit knows outliers happen.
const GATE: f64 = 16.27;

/// The twist of the wheels with the hardware's constant errors taken off, and its true
/// covariance (vx, vy, ω).
fn true_twist(
    rec: &Recording,
    model: &SensorModel,
    steer_rad: [f64; 4],
    speed_mps: [f64; 4],
) -> (Twist, Matrix3<f64>, bool) {
    let hw = &rec.hardware;
    let steer: [f64; 4] = std::array::from_fn(|i| steer_rad[i] - hw.steer_offsets_rad[i]);
    let speed: [f64; 4] = std::array::from_fn(|i| {
        speed_mps[i] / ((1.0 + hw.wheel_scales[i]) * (1.0 + hw.tyre_scale))
    });
    let o = solve(&rec.geometry, steer, speed, &OdometryConfig::default());
    if speed.iter().all(|s| *s == 0.0) {
        return (Twist::default(), Matrix3::zeros(), false);
    }
    // Least squares over the eight wheel-velocity components, each with its true variance:
    // along the wheel the speed noise, across it the steering noise times the speed.
    let mut n = Matrix3::zeros();
    let mut rows = Vec::with_capacity(8);
    for (i, w) in rec.geometry.wheels.iter().enumerate() {
        let (s, c) = steer[i].sin_cos();
        let along = model.wheel_speed_sd.0 + model.wheel_speed_sd.1 * speed[i].abs();
        let across = speed[i].abs() * model.steer_sd_rad.0;
        let rot = Matrix2::new(c, -s, s, c);
        let wc = rot * Matrix2::new(along * along, 0.0, 0.0, across * across) * rot.transpose();
        let a = SMatrix::<f64, 2, 3>::new(1.0, 0.0, -w.y_m, 0.0, 1.0, w.x_m);
        n += a.transpose() * a;
        rows.push((a, wc));
    }
    let Some(ni) = n.try_inverse() else {
        return (o.twist, Matrix3::zeros(), o.slip);
    };
    let mut mid = Matrix3::zeros();
    let mut expected = 0.0;
    for (a, wc) in rows {
        mid += a.transpose() * wc * a;
        expected += wc.trace() / 8.0;
    }
    // Where the residual says more than the noise model can (χ², 5 dof, 99.9 %: the wheels
    // re-steered within the cycle, a slip), the residual's own covariance, as the odometry
    // solver reports it.
    let rss = 8.0 * o.residual_rms_mps.powi(2);
    let cov = if rss / 5.0 > 4.1 * expected {
        ni * (rss / 5.0)
    } else {
        ni * mid * ni
    };
    (o.twist, cov, o.slip)
}

struct Filter {
    x: State,
    p: Cov,
    t_ns: u64,
}

/// Runs the limit over a recording of `model`'s sensors looking at `target`; outputs at every
/// IMU sample, scored like agvloc's.
pub fn run(rec: &Recording, model: &SensorModel, target: &Target) -> Vec<Output> {
    let hw = rec.hardware;
    let m = rec.mounting.rotation_centre_body_m;
    let white = model.vision_white_fraction.clamp(0.0, 1.0);
    let corr = (1.0 - white).sqrt();
    let tau = model.vibration_tau_s.max(1e-6);
    let (walk_sd, walk_tau) = model.gyro_bias_walk;
    let step = model.platform_step_rad;
    let (offset, drift, _) = model.hard.plc_stamp;
    let true_time =
        |t_ns: u64| ((t_ns as f64 * 1e-9 - offset) / (1.0 + drift) * 1e9).max(0.0) as u64;

    // Every event at the time it happened: a telegram's twist from the previous telegram's
    // time (the interval its speeds were counted over).
    enum Ev {
        Odo(Twist, Matrix3<f64>, f64, bool),
        Yaw(f64),
        Vision(Vector3<f64>, Matrix3<f64>),
    }
    let mut evs: Vec<(u64, Ev)> = Vec::with_capacity(rec.events.len());
    let mut prev_telegram: Option<u64> = None;
    for e in &rec.events {
        match e.reading {
            Reading::Wheels {
                steer_rad,
                speed_mps,
            } => {
                let t = true_time(e.t_ns);
                let start = prev_telegram.unwrap_or(t);
                prev_telegram = Some(t);
                let (tw, cov, slip) = true_twist(rec, model, steer_rad, speed_mps);
                evs.push((start, Ev::Odo(tw, cov, (t - start) as f64 * 1e-9, slip)));
            }
            Reading::YawRate(w) => evs.push((e.t_ns, Ev::Yaw(w - hw.gyro_bias_radps))),
            Reading::Vision { pose, cov, .. } => evs.push((e.t_ns, Ev::Vision(pose, cov))),
            Reading::Platform(_) => {}
        }
    }
    evs.sort_by_key(|e| e.0);

    let mut f: Option<Filter> = None;
    let mut first: Vec<(Vector3<f64>, Matrix3<f64>)> = Vec::new();
    let mut odo = (Twist::default(), Matrix3::zeros(), 0.0, false);
    let mut rate: Option<(f64, f64)> = None; // (yaw rate, its sample interval)
    let mut last_imu_ns: Option<u64> = None;
    let imu_sd = model.gyro_noise.0 * model.gyro_noise.1.sqrt();
    let mut out = Vec::new();
    for (t_ns, ev) in evs {
        if let Some(f) = f.as_mut() {
            predict(f, t_ns, &odo, rate, imu_sd, tau, (walk_sd, walk_tau));
        }
        match ev {
            Ev::Odo(tw, cov, interval, slip) => odo = (tw, cov, interval, slip),
            Ev::Yaw(w) => {
                let dt = last_imu_ns
                    .map_or(1.0 / model.imu_hz, |t| t_ns.saturating_sub(t) as f64 * 1e-9);
                last_imu_ns = Some(t_ns);
                rate = Some((w, dt));
                if let Some(f) = &f {
                    out.push(Output {
                        t_s: t_ns as f64 * 1e-9,
                        pose: f.x.fixed_rows::<3>(0).into_owned(),
                        cov: f.p.fixed_view::<3, 3>(0, 0).into_owned(),
                        validity: Validity::Tracking,
                        truth: rec.truth_at(t_ns),
                    });
                }
            }
            Ev::Vision(z, c) => {
                let yaw_var = (c[(2, 2)] - step * step / 12.0).max(0.0);
                match f.as_mut() {
                    // It starts, as agvloc does, from three frames in a row that agree (the
                    // runs begin standing still): an outlier first frame cannot lock it out.
                    None if !starts(&mut first, &z, &c) => {}
                    None => {
                        let th = z[2];
                        let (s, co) = th.sin_cos();
                        let cc = Vector2::new(z[0], z[1]) - Matrix2::new(co, -s, s, co) * m;
                        let mut x = State::zeros();
                        x[0] = cc[0];
                        x[1] = cc[1];
                        x[2] = th;
                        let mut p = Cov::zeros();
                        p.fixed_view_mut::<3, 3>(0, 0).copy_from(&(c * 4.0));
                        for i in 3..6 {
                            p[(i, i)] = 1.0;
                        }
                        p[(6, 6)] = walk_sd * walk_sd;
                        f = Some(Filter { x, p, t_ns });
                    }
                    Some(f) => update(f, &z, &c, yaw_var, step, m, target, white, corr),
                }
            }
        }
    }
    out
}

/// Whether frame `z` (covariance `c`) makes three in a row that agree (χ² of each difference
/// under both covariances within the gate).
fn starts(run: &mut Vec<(Vector3<f64>, Matrix3<f64>)>, z: &Vector3<f64>, c: &Matrix3<f64>) -> bool {
    let agrees = run.last().is_some_and(|(p, pc)| {
        let mut d = z - p;
        d[2] = wrap(d[2]);
        (c + pc)
            .try_inverse()
            .is_some_and(|i| d.dot(&(i * d)) <= GATE)
    });
    if !agrees {
        run.clear();
    }
    run.push((*z, *c));
    run.len() >= 3
}

fn predict(
    f: &mut Filter,
    t_ns: u64,
    odo: &(Twist, Matrix3<f64>, f64, bool),
    rate: Option<(f64, f64)>,
    imu_sd: f64,
    tau: f64,
    walk: (f64, f64),
) {
    let dt = t_ns.saturating_sub(f.t_ns) as f64 * 1e-9;
    f.t_ns = f.t_ns.max(t_ns);
    if dt <= 0.0 {
        return;
    }
    let (tw, tcov, interval, slip) = *odo;
    let (w, w_var) = match rate {
        Some((r, dt_imu)) => (r - f.x[6], imu_sd * imu_sd * dt_imu),
        None => (tw.omega_radps, tcov[(2, 2)] * interval),
    };
    let th = f.x[2];
    let mid = th + 0.5 * w * dt;
    let (s, c) = mid.sin_cos();
    let (vx, vy) = (tw.vx_mps, tw.vy_mps);
    let mut x = f.x;
    x[0] += (vx * c - vy * s) * dt;
    x[1] += (vx * s + vy * c) * dt;
    x[2] = wrap(th + w * dt);
    let phi = (-dt / tau).exp();
    let phib = (-dt / walk.1.max(1e-6)).exp();
    for i in 3..6 {
        x[i] *= phi;
    }
    x[6] *= phib;
    let mut fm = Cov::identity();
    let dpx = (-vx * s - vy * c) * dt;
    let dpy = (vx * c - vy * s) * dt;
    fm[(0, 2)] = dpx;
    fm[(1, 2)] = dpy;
    if rate.is_some() {
        fm[(0, 6)] = dpx * (-0.5 * dt);
        fm[(1, 6)] = dpy * (-0.5 * dt);
        fm[(2, 6)] = -dt;
    }
    for i in 3..6 {
        fm[(i, i)] = phi;
    }
    fm[(6, 6)] = phib;
    let inflate = if slip { 25.0 } else { 1.0 };
    let rot = Matrix2::new(c, -s, s, c);
    let pos = rot * tcov.fixed_view::<2, 2>(0, 0) * rot.transpose() * (interval * inflate * dt);
    let mut q = Cov::zeros();
    q.fixed_view_mut::<2, 2>(0, 0).copy_from(&pos);
    q[(2, 2)] = w_var * dt;
    for i in 3..6 {
        q[(i, i)] = 1.0 - phi * phi;
    }
    q[(6, 6)] = walk.0 * walk.0 * (1.0 - phib * phib);
    f.x = x;
    f.p = fm * f.p * fm.transpose() + q;
}

#[allow(clippy::too_many_arguments)]
fn update(
    f: &mut Filter,
    z: &Vector3<f64>,
    c: &Matrix3<f64>,
    yaw_var: f64,
    step: f64,
    m: Vector2<f64>,
    target: &Target,
    white: f64,
    corr: f64,
) {
    let th = f.x[2];
    let (s, co) = th.sin_cos();
    let rm = Matrix2::new(co, -s, s, co) * m;
    let rc = Vector2::new(f.x[0], f.x[1]) + rm;
    let los = rc - target.centre_m;
    let d = los.norm().max(1e-6);
    let u = los / d;
    let up = Vector2::new(-u[1], u[0]);
    let cp = c.fixed_view::<2, 2>(0, 0).into_owned();
    let major = (u.dot(&(cp * u))).max(0.0).sqrt();
    let minor = (up.dot(&(cp * up))).max(0.0).sqrt();
    let yaw_sd = yaw_var.sqrt();
    let lu = u * (major * corr);
    let lp = up * (minor * corr);
    let h_pos = rc + lu * f.x[3] + lp * f.x[4];
    let h_yaw = th + yaw_sd * corr * f.x[5];
    let resid = Vector3::new(z[0] - h_pos[0], z[1] - h_pos[1], wrap(z[2] - h_yaw));
    let mut h = SMatrix::<f64, 3, 7>::zeros();
    h[(0, 0)] = 1.0;
    h[(1, 1)] = 1.0;
    // d(R·m)/dθ = (−R·m)⊥.
    h[(0, 2)] = -rm[1];
    h[(1, 2)] = rm[0];
    h[(2, 2)] = 1.0;
    h[(0, 3)] = lu[0];
    h[(1, 3)] = lu[1];
    h[(0, 4)] = lp[0];
    h[(1, 4)] = lp[1];
    h[(2, 5)] = yaw_sd * corr;
    let mut r = Matrix3::zeros();
    r.fixed_view_mut::<2, 2>(0, 0).copy_from(&(cp * white));
    r[(2, 2)] = yaw_var * white + step * step / 12.0;
    let sm = h * f.p * h.transpose() + r;
    let Some(si) = sm.try_inverse() else {
        return;
    };
    if resid.dot(&(si * resid)) > GATE {
        return;
    }
    let k = f.p * h.transpose() * si;
    f.x += k * resid;
    f.x[2] = wrap(f.x[2]);
    let ikh = Cov::identity() - k * h;
    f.p = ikh * f.p * ikh.transpose() + k * r * k.transpose();
}
