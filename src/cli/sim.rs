//! `agvloc sim`: the simulated hall. Simulates the AGV on a scenario's path with the paper's
//! sensors, runs seven estimators on the same data and scores them against the ground truth
//! (see `docs/accuracy.md`); or, with `--realtime`, plays the simulated devices onto the bus.

use super::{print_json, Global};
use agvloc_mocks::calibration::{
    calibrated_agv, calibrated_back_chain, residuals, working_bias, Agv, Method, Procedure,
};
use agvloc_mocks::sensors::SensorModel;
use agvloc_mocks::sim::{
    run_cameras, Report, Scenario, AGVLOC, LIMIT, METHODS, PAPER, PAPER_TUNED,
};
use anyhow::{bail, Context};
use serde_json::{json, Value};
use std::path::PathBuf;
use std::time::Instant;

/// How vision is simulated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum VisionMode {
    /// The documented error model of the vision pose (fast).
    Model,
    /// Rendered LED frames through the vision library.
    Render,
}

/// How the simulated AGV is calibrated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CalibrationArg {
    /// agvloc's control-centre calibration.
    Agvloc,
    /// The paper's Eq. 9.
    Paper,
    /// None needed: ideal hardware.
    Ideal,
}

impl From<CalibrationArg> for Method {
    fn from(c: CalibrationArg) -> Self {
        match c {
            CalibrationArg::Agvloc => Method::Agvloc,
            CalibrationArg::Paper => Method::Paper,
            CalibrationArg::Ideal => Method::Ideal,
        }
    }
}

/// Options of `agvloc sim`.
#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// The scenario: paper-kinematic (Fig. 15's path), paper-static (Table 1's 20 stations),
    /// target-loss (the camera blocked for 6 s while driving), paper-hard (every error source
    /// on), long-path (58 m past seven targets, handing over between them) or
    /// long-path-blocked (the same with each camera blocked for 10 s in turn).
    #[arg(long, default_value = "paper-kinematic")]
    scenario: Scenario,
    /// Cameras on the simulated AGV: 1 (front) or 2 (front and back, each on its own platform
    /// with its own calibration; the long-path scenarios only).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=2))]
    cameras: u8,
    /// Seed of every random draw: the same seed gives the same result.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Seconds of the path to run (default: all of it; static: seconds per station).
    #[arg(long, value_parser = super::args::positive_f64)]
    duration: Option<f64>,
    /// How vision is simulated.
    #[arg(long, value_enum, default_value_t = VisionMode::Model)]
    vision: VisionMode,
    /// Write PNG plots (trajectory, errors over time, covariance ellipses) into this directory.
    #[arg(long)]
    plots: Option<PathBuf>,
    /// How the simulated AGV is calibrated before the run: `agvloc` (the control-centre
    /// calibration with range scale and bearing, docs/calibration.md), `paper` (Eq. 9's offset
    /// only, with the yaw offset), or `ideal` (hardware exactly as drawn: no bias for any
    /// estimator to see).
    #[arg(long, value_enum, default_value_t = CalibrationArg::Agvloc)]
    calibration: CalibrationArg,
    /// Write the simulated calibration's stations as the CSV `agvloc calibrate
    /// control-centre --stations` reads (a worked example of the procedure).
    #[arg(long, value_name = "F.csv")]
    write_stations: Option<PathBuf>,
    /// The mount vibration's time constant, s (0.01–5; default: the documented 0.1 s, or for
    /// paper-hard one drawn per seed within 0.05–1 s). agvloc is not told it: it measures it
    /// from a simulated standstill through `calibrate vibration`.
    #[arg(long, value_parser = super::args::positive_f64, value_name = "S")]
    vibration_tau: Option<f64>,
    /// The hall's further error sources to switch on (any scenario), comma-separated: outliers,
    /// platform-timing, exposure-jitter, plc-clock, all or none (default: paper-hard all,
    /// the others none). Their sizes: docs/accuracy.md.
    #[arg(long, value_name = "LIST")]
    hard_errors: Option<String>,
    /// Also write the run's sensor streams as the live stack sees them on the bus, the ground
    /// truth (`sim/truth`) and agvloc's poses (`sim/agvloc`) to this MCAP file; it prints the
    /// `agvloc fusion` flags that reproduce agvloc's row from it (docs/recording.md).
    #[arg(long, value_name = "F.mcap")]
    record: Option<PathBuf>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
    /// Publish the simulated devices and agvloc's fused pose on the bus at real-time pace,
    /// as a live source for other nodes and the diagnostics. It publishes into the
    /// simulation's bus domain `agvloc-sim` unless --domain names another.
    #[arg(long)]
    realtime: bool,
    /// With --realtime: publish into the production bus domain (`agvloc`) although a
    /// deployed system may be reading it. Without this, --domain agvloc is refused.
    #[arg(long, requires = "realtime")]
    into_production: bool,
    /// With --realtime: also publish `camera/frame`, the LED target rendered from the camera's
    /// true pose, this many frames a second (full 2560×2048 frames; 0: none). A picture for
    /// `agvloc view`, not the sensor model's measurements.
    #[arg(long, default_value_t = 0.0, requires = "realtime", value_parser = super::args::frame_rate_hz)]
    frames_hz: f64,
}

impl SimArgs {
    /// Whether this is `sim --realtime` (a node that runs until stopped).
    pub fn realtime(&self) -> bool {
        self.realtime
    }
}

/// Runs `agvloc sim`.
pub fn sim(global: &Global, a: SimArgs) -> anyhow::Result<()> {
    if let Some(d) = a.duration {
        if !(d.is_finite() && d > 0.0 && d <= 3600.0) {
            bail!("--duration must be between 0 and 3600 s, not {d}");
        }
    }
    if a.cameras == 2 && !a.scenario.is_long_path() {
        bail!(
            "--cameras 2 needs a long-path scenario: {} is the paper's set-up of one camera on \
             one target",
            a.scenario
        );
    }
    if a.scenario.is_long_path() && a.vision == VisionMode::Render {
        bail!(
            "--vision render draws one target; {} has seven (its vision is the error model)",
            a.scenario
        );
    }
    if a.cameras == 2 && a.realtime {
        bail!("--cameras 2 is scored or recorded: --realtime plays one camera's devices");
    }
    if a.realtime {
        let domain = super::simulation_domain(global, a.into_production)?;
        let global = super::Global {
            domain,
            verbose: global.verbose,
        };
        return super::simlive::realtime(&global, a.scenario, a.seed, a.duration, a.frames_hz);
    }
    let started = Instant::now();
    let bar = if a.json {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(1000)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {percent}%")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(format!("simulating {}", a.scenario));
    let mut model = a.scenario.model(&SensorModel::default(), a.seed);
    if let Some(tau) = a.vibration_tau {
        if !(0.01..=5.0).contains(&tau) {
            bail!("--vibration-tau must be between 0.01 and 5 s, not {tau}");
        }
        model.vibration_tau_s = tau;
    }
    if let Some(list) = &a.hard_errors {
        model.hard = hard_errors(list)?;
    }
    if a.vision == VisionMode::Render {
        model.vision = agvloc_mocks::sensors::VisionMode::Render;
    }
    let agv = calibrated_agv(&model, a.calibration.into(), &Procedure::default(), a.seed)
        .context("the simulated calibration failed")?;
    if let Some(p) = &a.write_stations {
        std::fs::write(p, agvloc_fusion::files::stations_csv(&agv.stations))
            .with_context(|| format!("cannot write {}", p.display()))?;
    }
    let back = if a.cameras == 2 {
        Some(
            calibrated_back_chain(&model, a.calibration.into(), &Procedure::default(), a.seed)
                .context("the simulated calibration of the back camera failed")?,
        )
    } else {
        None
    };
    let report = run_cameras(a.scenario, &agv, back.as_ref(), a.duration, &mut |f| {
        bar.set_position((f * 1000.0) as u64)
    });
    let recorded = match &a.record {
        Some(p) => Some(super::simrecord::record(
            p,
            a.scenario,
            &agv,
            back.as_ref(),
            a.duration,
        )?),
        None => None,
    };
    bar.finish_and_clear();
    let runtime_s = started.elapsed().as_secs_f64();
    let mut written = Vec::new();
    if let Some(dir) = &a.plots {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the plot directory {}", dir.display()))?;
        written = super::simplot::plots(&report, dir)?;
    }
    let failure = report.methods[AGVLOC].failure.map(|why| {
        format!(
            "agvloc failed on {} seed {}: {why}",
            report.scenario, report.seed
        )
    });
    if a.json {
        let mut v = to_json(&report);
        v["runtime_s"] = json!(runtime_s);
        if let Some(f) = &failure {
            v["error"] = json!({"message": f});
        }
        if let Some(r) = &recorded {
            v["record"] = serde_json::to_value(r)?;
        }
        v["plots"] = json!(written
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>());
        print_json(&v)?;
    } else {
        out!("{}", table(&report));
        outln!("runtime {runtime_s:.2} s");
        for p in written {
            outln!("wrote {}", p.display());
        }
        if let Some(r) = &recorded {
            let n: u64 = r.messages.values().sum();
            outln!(
                "recorded {n} messages to {}; agvloc's row again from it:",
                r.path
            );
            outln!(
                "  agvloc replay {} --speed 0 --wait-for-subscribers --topic odometry/twist \
                 --topic imu/sample --topic vision/pose & agvloc fusion --lossless {}",
                r.path,
                r.fusion_flags.join(" ")
            );
        }
    }
    // A result that is not one fails the command, loudly (after printing it).
    if let Some(why) = report.methods[AGVLOC].failure {
        bail!(
            "agvloc failed on {} seed {}: {why}",
            report.scenario,
            report.seed
        );
    }
    Ok(())
}

/// The error sources named in `list` at their documented sizes.
fn hard_errors(list: &str) -> anyhow::Result<agvloc_mocks::sensors::HardErrors> {
    use agvloc_mocks::sensors::HardErrors;
    let on = HardErrors::on();
    let mut h = HardErrors::default();
    for name in list.split(',').map(str::trim).filter(|n| !n.is_empty()) {
        match name {
            "all" => h = on,
            "none" => h = HardErrors::default(),
            "outliers" => h.outliers = on.outliers,
            "platform-timing" => h.platform_timing_s = on.platform_timing_s,
            "exposure-jitter" => h.exposure_jitter_s = on.exposure_jitter_s,
            "plc-clock" => h.plc_stamp = on.plc_stamp,
            other => bail!(
                "--hard-errors: unknown `{other}` (outliers, platform-timing, exposure-jitter, \
                 plc-clock, all, none)"
            ),
        }
    }
    Ok(h)
}

/// `a / b`, or null where either is not a result.
fn ratio(r: &Report, a: usize, b: usize) -> Value {
    let (ma, mb) = (&r.methods[a], &r.methods[b]);
    if ma.failure.is_some() || mb.failure.is_some() {
        return Value::Null;
    }
    num(ma.position_rmse_mm / mb.position_rmse_mm)
}

/// Rounded to what is meaningful (six decimals), so that the same seed prints the same bytes.
fn num(v: f64) -> Value {
    super::rounded_json(v, 6)
}

/// The JSON contract of docs/fusion.md (without `runtime_s`, which the caller adds).
pub fn to_json(r: &Report) -> Value {
    let mut methods = serde_json::Map::new();
    for (name, m) in METHODS.iter().zip(&r.methods) {
        methods.insert(
            (*name).to_string(),
            json!({
                "position_rmse_mm": num(m.position_rmse_mm),
                "position_max_mm": num(m.position_max_mm),
                "yaw_rmse_deg": num(m.yaw_rmse_deg),
                "output_rate_hz": num(m.output_rate_hz),
                "position_rmse_all_mm": num(m.position_rmse_all_mm),
                "availability": num(m.availability),
                "nees_median": num(m.nees_median),
                "failed": m.failure,
            }),
        );
    }
    let outage = |d: &agvloc_mocks::sim::DeadReckoning| {
        json!({
            "outage_s": num(d.outage_s),
            "max_error_mm": num(d.max_error_mm),
            "error_at_5s_mm": num(d.error_at_5s_mm),
            "dead_reckoning_s": num(d.dead_reckoning_s),
            "lost_s": num(d.lost_s),
            "valid_past_limit": d.valid_past_limit,
            "back_to_tracking_s": num(d.back_to_tracking_s),
        })
    };
    let dead_reckoning = match r.dead_reckoning() {
        Some(d) => outage(d),
        None => json!({"outage_s": 0.0, "max_error_mm": Value::Null}),
    };
    let st = &r.agvloc_stats;
    let vibration = match &r.agv.vibration {
        Ok(f) => json!({
            "correlation_share": num(f.correlation.share),
            "correlation_tau_s": num(f.correlation.tau_s),
            "fit_rms": num(f.fit_rms),
            "poor_fit": f.poor_fit,
            "outliers": f.outliers,
            "true_tau_s": num(r.agv.model.vibration_tau_s),
            "true_share": num(1.0 - r.agv.model.vision_white_fraction),
        }),
        Err(e) => json!({"error": e.to_string()}),
    };
    let mut v = json!({
        "scenario": r.scenario.name(),
        "seed": r.seed,
        "duration_s": num(r.duration_s),
        "methods": methods,
        "ratios": {
            "agvloc_to_paper": ratio(r, AGVLOC, PAPER),
            "agvloc_to_paper_tuned": ratio(r, AGVLOC, PAPER_TUNED),
            "agvloc_to_limit": ratio(r, AGVLOC, LIMIT),
        },
        "dead_reckoning": dead_reckoning,
        "outages": r.outages.iter().map(outage).collect::<Vec<_>>(),
        "camera_blocks": r
            .camera_blocks
            .iter()
            .map(|(c, d)| {
                let mut v = outage(d);
                v["camera"] = json!(c);
                v
            })
            .collect::<Vec<_>>(),
        "agvloc": {
            "vision_rejected": st.rejected,
            "reinitialisations": st.reinitialisations,
            "odometry_scale": num(r.agvloc_scale.0),
            "odometry_scale_sd": num(r.agvloc_scale.1),
            "true_tyre_scale": num(r.agv.hardware.tyre_scale),
        },
        "vibration_calibration": vibration,
        "output_rate_hz": num(r.methods[AGVLOC].output_rate_hz),
        "calibration": calibration_json(&r.agv),
        "cameras": r.cameras,
    });
    let node = &r.agvloc_node;
    v["agvloc"]["vision_by_camera"] = json!(node.vision_by_camera[..usize::from(r.cameras)]);
    v["agvloc"]["vision_used_by_camera"] =
        json!(node.vision_used_by_camera[..usize::from(r.cameras)]);
    if let Some(b) = &r.back {
        v["back_calibration"] = calibration_json(b);
        v["chain_relation"] = relation_json(&r.agv, b);
        v["chain_relation"]["online"] = super::chain_relation_json(r.agvloc_relation);
    }
    if r.scenario.is_long_path() {
        v["handovers"] = r
            .handovers
            .iter()
            .map(|h| {
                json!({
                    "camera": h.handover.camera,
                    "t_s": num(h.handover.t_s),
                    "from_target": h.handover.from,
                    "to_target": h.handover.to,
                    "turn_s": num(h.handover.turn_s),
                    "max_error_mm": num(h.max_error_mm),
                    "invalid_s": num(h.invalid_s),
                })
            })
            .collect();
        v["handover_max_error_mm"] = num(handover_max(r));
    }
    if !r.stations.is_empty() {
        v["stations"] = r
            .stations
            .iter()
            .map(|s| {
                let mut m = serde_json::Map::new();
                for (name, e) in METHODS.iter().zip(&s.errors) {
                    m.insert(
                        (*name).to_string(),
                        json!({"position_error_mm": num(e.0), "yaw_error_deg": num(e.1)}),
                    );
                }
                json!({
                    "x_mm": num(s.truth[0] * 1e3),
                    "y_mm": num(s.truth[1] * 1e3),
                    "yaw_deg": num(s.truth[2].to_degrees()),
                    "distance_m": num(s.distance_m),
                    "errors": m,
                })
            })
            .collect();
    }
    v
}

/// The simulated AGV's calibration: what was fitted, what the hardware really is, and what
/// is left (to first order in the modelled vision).
fn calibration_json(agv: &Agv) -> Value {
    let h = &agv.hardware;
    let b = &agv.belief;
    let (range, bearing, mounting, yaw) = residuals(agv);
    let (bias_rms, bias_max) = working_bias(agv);
    let mm = |v: nalgebra::Vector2<f64>| json!([num(v[0] * 1e3), num(v[1] * 1e3)]);
    json!({
        "method": agv.method.name(),
        "stations": agv.fit.as_ref().map_or(0, |f| f.residuals_m.len()),
        "station_rms_mm": agv.fit.as_ref().map_or(Value::Null, |f| num(f.rms_m * 1e3)),
        "fitted": {
            "rotation_centre_body_mm": mm(b.mounting.rotation_centre_body_m),
            "yaw_offset_deg": num(b.vision.yaw_offset_rad.to_degrees()),
            "range_scale": num(b.vision.correction.range_scale),
            "bearing_offset_deg": num(b.vision.correction.bearing_offset_rad.to_degrees()),
        },
        "hardware": {
            "rotation_centre_body_mm": mm(h.mounting.rotation_centre_body_m),
            "platform_zero_deg": num(h.platform_zero_rad.to_degrees()),
            "focal_length_error_ppm": num(h.focal_err * 1e6),
            "principal_point_error_px": num(h.pp_err * agv.model.focal_px),
        },
        "residual": {
            "range_ppm": num(range * 1e6),
            "bearing_urad": num(bearing * 1e6),
            "rotation_centre_mm": num(mounting * 1e3),
            "yaw_deg": num(yaw.to_degrees()),
            "working_area_bias_rms_mm": num(bias_rms * 1e3),
            "working_area_bias_max_mm": num(bias_max * 1e3),
        },
    })
}

/// The relation between the two camera chains as their calibrations give it (the back
/// rotation centre from the front one, and the difference of their yaw offsets' errors)
/// against the hardware's: what the two chains disagree by when both see.
fn relation_json(front: &Agv, back: &Agv) -> Value {
    let fitted =
        back.belief.mounting.rotation_centre_body_m - front.belief.mounting.rotation_centre_body_m;
    let hardware = back.hardware.mounting.rotation_centre_body_m
        - front.hardware.mounting.rotation_centre_body_m;
    // Each chain's yaw error as its calibration left it.
    let yaw_err = |a: &Agv| residuals(a).3;
    let mm = |v: nalgebra::Vector2<f64>| json!([num(v[0] * 1e3), num(v[1] * 1e3)]);
    json!({
        "back_from_front_mm": mm(fitted),
        "hardware_back_from_front_mm": mm(hardware),
        "error_mm": num((fitted - hardware).norm() * 1e3),
        // What the fusion's online relation should find of it: a rotation centre fitted e too
        // far out puts that chain's control centre e short (less the range-scale part, which
        // depends on where the cameras look).
        "mount_back_minus_front_mm": mm(hardware - fitted),
        "yaw_error_deg": num(agvloc_fusion::sr_cdkf::wrap(yaw_err(back) - yaw_err(front)).to_degrees()),
    })
}

/// The largest error of agvloc's valid outputs across any hand-over, mm (NaN: none).
fn handover_max(r: &Report) -> f64 {
    r.handovers
        .iter()
        .map(|h| h.max_error_mm)
        .filter(|e| e.is_finite())
        .fold(f64::NAN, f64::max)
}

/// The human-readable table.
pub fn table(r: &Report) -> String {
    let mut s = format!(
        "agvloc sim: scenario {}, seed {}, {:.1} s simulated\n\n",
        r.scenario, r.seed, r.duration_s
    );
    let static_ = !r.stations.is_empty();
    if static_ {
        s += "error of the mean pose at each of the 20 stations (the paper's Table 1)\n\n";
        s += "station  distance_m";
        for m in METHODS {
            s += &format!("  {m:>15}");
        }
        s += "\n";
        for (i, st) in r.stations.iter().enumerate() {
            s += &format!("{:>7}  {:>10.2}", i + 1, st.distance_m);
            for e in &st.errors {
                s += &format!("  {:>6.2} mm {:>+6.3}°", e.0, e.1);
            }
            s += "\n";
        }
        s += "\n";
    }
    s += &format!(
        "{:<13} {:>17} {:>16} {:>13} {:>8} {:>13} {:>5}\n",
        "method",
        if static_ {
            "station_rms_mm"
        } else {
            "position_rmse_mm"
        },
        "position_max_mm",
        "yaw_rmse_deg",
        "rate_hz",
        "availability",
        "NEES"
    );
    for (name, m) in METHODS.iter().zip(&r.methods) {
        let rate = if static_ {
            "-".to_string()
        } else {
            format!("{:.1}", m.output_rate_hz)
        };
        if let Some(why) = m.failure {
            s += &format!(
                "{name:<13} FAILED: {why} (availability {:.3})\n",
                m.availability
            );
            continue;
        }
        s += &format!(
            "{:<13} {:>17.2} {:>16.2} {:>13.4} {:>8} {:>13.3} {:>5.1}\n",
            name,
            m.position_rmse_mm,
            m.position_max_mm,
            m.yaw_rmse_deg,
            rate,
            m.availability,
            m.nees_median
        );
    }
    if !static_ {
        let f = |a: usize, b: usize| {
            let v = ratio(r, a, b);
            v.as_f64().map_or("-".to_string(), |x| format!("{x:.2}"))
        };
        s += &format!(
            "\nagvloc ÷ paper {}, ÷ paper_tuned {}, ÷ limit {}; {} frames rejected, {} \
             re-initialisations; tyres' scale error {:+.2} % estimated (σ {:.2} %), {:+.2} % true\n",
            f(AGVLOC, PAPER),
            f(AGVLOC, PAPER_TUNED),
            f(AGVLOC, LIMIT),
            r.agvloc_stats.rejected,
            r.agvloc_stats.reinitialisations,
            -r.agvloc_scale.0 * 100.0,
            r.agvloc_scale.1 * 100.0,
            r.agv.hardware.tyre_scale * 100.0
        );
    }
    let (range, bearing, mounting, yaw) = residuals(&r.agv);
    let (bias_rms, bias_max) = working_bias(&r.agv);
    s += &format!(
        "\ncalibration {}: left {:+.1} ppm of range, {:+.1} µrad of bearing, {:.2} mm of \
         rotation centre, {:+.4}° of yaw; vision's bias over the working area {:.2} mm RMS, \
         {:.2} mm at most\n",
        r.agv.method.name(),
        range * 1e6,
        bearing * 1e6,
        mounting * 1e3,
        yaw.to_degrees(),
        bias_rms * 1e3,
        bias_max * 1e3
    );
    if let Some(b) = &r.back {
        let (range, bearing, mounting, yaw) = residuals(b);
        let (bias_rms, bias_max) = working_bias(b);
        s += &format!(
            "back camera's calibration: left {:+.1} ppm of range, {:+.1} µrad of bearing, \
             {:.2} mm of rotation centre, {:+.4}° of yaw; bias {:.2} mm RMS, {:.2} mm at most\n",
            range * 1e6,
            bearing * 1e6,
            mounting * 1e3,
            yaw.to_degrees(),
            bias_rms * 1e3,
            bias_max * 1e3
        );
    }
    if r.scenario.is_long_path() {
        let n = &r.agvloc_node;
        let used: Vec<String> = (0..usize::from(r.cameras))
            .map(|c| {
                format!(
                    "camera {c} {} of {} frames",
                    n.vision_used_by_camera[c], n.vision_by_camera[c]
                )
            })
            .collect();
        let turns: Vec<String> = r
            .handovers
            .iter()
            .map(|h| {
                let id = |t: Option<u16>| t.map_or("-".to_string(), |t| t.to_string());
                format!(
                    "  camera {} at {:6.1} s: target {} → {} (turn {:.1} s), agvloc's largest \
                     error {:.2} mm, {:.2} s not valid\n",
                    h.handover.camera,
                    h.handover.t_s,
                    id(h.handover.from),
                    id(h.handover.to),
                    h.handover.turn_s,
                    h.max_error_mm,
                    h.invalid_s
                )
            })
            .collect();
        s += &format!(
            "\n{} camera(s); agvloc used {}; {} hand-overs, the largest error across one \
             {:.2} mm:\n{}",
            r.cameras,
            used.join(", "),
            r.handovers.len(),
            handover_max(r),
            turns.concat()
        );
    }
    for (c, d) in &r.camera_blocks {
        s += &format!(
            "\ncamera {c} blocked for {:.1} s, the other still seeing: dead reckoning {:.2} s, \
             lost {:.2} s, max error {:.2} mm\n",
            d.outage_s, d.dead_reckoning_s, d.lost_s, d.max_error_mm
        );
    }
    for d in &r.outages {
        s += &format!(
            "\ntarget lost for {:.1} s: dead reckoning {:.2} s, max error {:.2} mm, \
             error after 5 s {:.2} mm; then lost for {:.2} s ({} valid outputs past the limit); \
             tracking again {:.2} s after it\n",
            d.outage_s,
            d.dead_reckoning_s,
            d.max_error_mm,
            d.error_at_5s_mm,
            d.lost_s,
            d.valid_past_limit,
            d.back_to_tracking_s
        );
    }
    s
}
