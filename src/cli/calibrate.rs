//! `agvloc calibrate target|rotation-centre|control-centre`: the three calibrations of
//! docs/design.md §3.4–3.7 from CSV measurements (header line with units) to TOML (docs/calibration.md).

use super::print_json;
use agvloc_fusion::calibration::{
    control_centre, place_target, rotation_centre, vibration, ControlFit, ControlStation,
    VisionSample,
};
use agvloc_fusion::files::{self, CalibrationFile};
use agvloc_fusion::pnp::Pose;
use agvloc_fusion::target::{Led, Target};
use anyhow::{bail, Context};

use serde_json::json;
use std::path::{Path, PathBuf};

/// The calibrations.
#[derive(Debug, clap::Subcommand)]
pub enum CalibrateCommand {
    /// Place a target's LEDs in the world: CMM coordinates + ball seats measured by CMM and
    /// laser tracker → target.toml.
    Target(TargetArgs),
    /// The platform's rotation centre in the camera frame from views of two targets at
    /// several AGV stations (paper Eq. 2–8) → calibration.toml.
    RotationCentre(RotationCentreArgs),
    /// The rotation centre's place on the AGV, the yaw offset and the vision correction from
    /// stations with laser-tracker truth (paper Eq. 9, extended) → calibration.toml.
    ControlCentre(ControlCentreArgs),
    /// Vision's vibration from a recording made while the AGV stands: the fusion node's
    /// --vision-vibration-mm/-deg and --vision-correlation.
    Vibration(VibrationArgs),
}

/// Options of `calibrate vibration`.
#[derive(Debug, clap::Args)]
pub struct VibrationArgs {
    /// An MCAP recording (`agvloc record`) with `vision/pose`, the AGV standing still for a
    /// minute or more, the target in view.
    #[arg(long)]
    recording: PathBuf,
    /// The camera whose poses to take: 0 the front (or only) one, 1 the back one (its result
    /// is `[fusion.back]`'s). A recording of two cameras is refused without it.
    #[arg(long, value_parser = clap::value_parser!(u32).range(0..=1))]
    camera: Option<u32>,
    /// The hall's targets (targets.toml, or the one target.toml): with them it also prints how
    /// far from its target the AGV stood (`vision_vibration_at_m`), so that the fusion grows
    /// the vibration to each frame's own distance (docs/fusion.md).
    #[arg(long, value_name = "FILE")]
    targets: Option<PathBuf>,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Options of `calibrate target`.
#[derive(Debug, clap::Args)]
pub struct TargetArgs {
    /// The LEDs in the CMM frame: CSV with columns `id,x_mm,y_mm,z_mm`.
    #[arg(long)]
    leds: PathBuf,
    /// The ball seats in both frames: CSV with columns
    /// `ball,cmm_x_mm,cmm_y_mm,cmm_z_mm,world_x_mm,world_y_mm,world_z_mm` (≥ 3, not in a line).
    #[arg(long)]
    balls: PathBuf,
    /// The target's name in target.toml.
    #[arg(long, default_value = "T1")]
    name: String,
    /// Refuse the result if a ball misses by more than this, mm (a seat measured wrong).
    #[arg(value_parser = super::args::positive_f64, long, default_value_t = 0.2)]
    max_residual_mm: f64,
    /// Where to write target.toml (the LEDs in the world frame).
    #[arg(long)]
    out: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Options of `calibrate rotation-centre`.
#[derive(Debug, clap::Args)]
pub struct RotationCentreArgs {
    /// Camera poses, world → camera as `agvloc locate` prints them: CSV with columns
    /// `station,rvec_x_rad,rvec_y_rad,rvec_z_rad,tvec_x_mm,tvec_y_mm,tvec_z_mm`; ≥ 2 views per
    /// station (two targets, or one from two platform angles), the AGV still.
    #[arg(long)]
    views: PathBuf,
    /// calibration.toml to write; its other keys are kept if it exists.
    #[arg(long)]
    out: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// What `calibrate control-centre` fits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FitArg {
    /// The offset, the yaw offset, and the range scale and bearing about the target.
    Full,
    /// The paper's Eq. 9: the offset (and the yaw offset with truth yaw).
    Offset,
}

/// Options of `calibrate control-centre`.
#[derive(Debug, clap::Args)]
pub struct ControlCentreArgs {
    /// Stations: CSV with columns
    /// `station,rc_x_mm,rc_y_mm,agv_yaw_deg,target_x_mm,target_y_mm,truth_x_mm,truth_y_mm,truth_yaw_deg`:
    /// the rotation centre and AGV yaw `agvloc locate --calibration OUT` reports (the mean
    /// while the AGV stands), the centre of the target it saw, and the laser tracker's control
    /// centre and yaw (`truth_yaw_deg` may be empty); optionally `cov_xx_mm2,cov_xy_mm2,cov_yy_mm2`,
    /// the covariance `locate` reports for the rotation centre, to weight the stations.
    #[arg(long)]
    stations: PathBuf,
    /// What to fit.
    #[arg(long, value_enum, default_value_t = FitArg::Full)]
    fit: FitArg,
    /// calibration.toml: the stations were recorded with it (its yaw offset and correction
    /// are undone before the fit); the result is written back, other keys kept.
    #[arg(long)]
    out: PathBuf,
    /// Also draw the stations and their residuals (PNG).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Runs `agvloc calibrate …`.
pub fn run(c: CalibrateCommand) -> anyhow::Result<()> {
    match c {
        CalibrateCommand::Target(a) => target(a),
        CalibrateCommand::RotationCentre(a) => rotation_centre_cmd(a),
        CalibrateCommand::ControlCentre(a) => control_centre_cmd(a),
        CalibrateCommand::Vibration(a) => vibration_cmd(a),
    }
}

/// Writes `text` to `path` only if `check` (the file's own reader) accepts it, through a
/// temporary file in the same folder that is synced and then renamed over `path`: a refused
/// result, a crash or a full disk never destroys the good file that was there.
pub(crate) fn write_checked<T>(
    path: &Path,
    text: &str,
    check: impl Fn(&str, &str) -> Result<T, files::FileError>,
) -> anyhow::Result<()> {
    use std::io::Write as _;
    let name = path.display().to_string();
    check(text, &name)
        .map_err(|e| anyhow::anyhow!("not written, its readers would refuse it: {e}"))?;
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".to_owned());
    let tmp = path.with_file_name(format!(".{file_name}.{}.tmp", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(text.as_bytes())?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.with_context(|| format!("cannot write {name}"))
}

/// The largest RMS residual a control-centre fit may leave and still be written: the
/// procedure's stations agree within a few millimetres; metres of residual mean wrong units
/// (yaw in radians, positions in metres) or mixed-up columns.
const MAX_CONTROL_RMS_MM: f64 = 50.0;

/// The existing calibration.toml at `path`, or the neutral one if there is none.
fn existing(path: &Path) -> anyhow::Result<CalibrationFile> {
    if path.exists() {
        Ok(files::load_calibration(path)?)
    } else {
        Ok(CalibrationFile::default())
    }
}

fn target(a: TargetArgs) -> anyhow::Result<()> {
    let leds = files::load_with(&a.leds, files::parse_leds_csv)?;
    let balls = files::load_with(&a.balls, files::parse_balls_csv)?;
    let pairs: Vec<_> = balls.iter().map(|b| (b.cmm_m, b.world_m)).collect();
    let p = place_target(&pairs).map_err(|e| anyhow::anyhow!("{}: {e}", a.balls.display()))?;
    for (b, r) in balls.iter().zip(&p.residuals_m) {
        if r * 1e3 > a.max_residual_mm {
            bail!(
                "{}: ball {} misses by {:.3} mm after the fit (limit {} mm): re-measure its seat",
                a.balls.display(),
                b.name,
                r * 1e3,
                a.max_residual_mm
            );
        }
    }
    let placed: Vec<Led> = leds
        .iter()
        .map(|l| Led {
            id: l.id,
            position_m: p.transform.apply(&l.position_m),
        })
        .collect();
    let t = Target::new(a.name.clone(), placed)
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.leds.display()))?;
    write_checked(&a.out, &files::target_toml(&t), files::parse_target)?;
    let (roll, pitch, yaw) = p.transform.r.euler_angles();
    if a.json {
        print_json(&json!({
            "balls": balls.iter().zip(&p.residuals_m).map(|(b, r)| json!({
                "ball": b.name, "residual_mm": r * 1e3,
            })).collect::<Vec<_>>(),
            "rms_mm": p.rms_m * 1e3,
            "rotation_rpy_deg": [roll.to_degrees(), pitch.to_degrees(), yaw.to_degrees()],
            "translation_mm": (p.transform.t * 1e3).as_slice(),
            "leds": t.leds.len(),
            "out": a.out.display().to_string(),
        }))
    } else {
        for (b, r) in balls.iter().zip(&p.residuals_m) {
            outln!("ball {:>6}: residual {:.3} mm", b.name, r * 1e3);
        }
        outln!(
            "RMS {:.3} mm over {} balls; {} LEDs written to {}",
            p.rms_m * 1e3,
            balls.len(),
            t.leds.len(),
            a.out.display()
        );
        Ok(())
    }
}

fn rotation_centre_cmd(a: RotationCentreArgs) -> anyhow::Result<()> {
    let stations = files::load_with(&a.views, files::parse_views_csv)?;
    let poses: Vec<Vec<Pose>> = stations.iter().map(|(_, v)| v.clone()).collect();
    let f = rotation_centre(&poses).map_err(|e| anyhow::anyhow!("{}: {e}", a.views.display()))?;
    let mut cal = existing(&a.out)?;
    cal.vision.rotation_centre_cam_m = f.rotation_centre_cam_m;
    write_checked(
        &a.out,
        &files::calibration_toml(&cal),
        files::parse_calibration,
    )?;
    let x = f.rotation_centre_cam_m * 1e3;
    if a.json {
        print_json(&json!({
            "rotation_centre_cam_mm": x.as_slice(),
            "free_axis": f.free_axis.map(|v| v.as_slice().to_vec()),
            "stations": stations.iter().zip(&f.residuals_m).map(|((s, v), r)| json!({
                "station": s, "views": v.len(), "residual_mm": r * 1e3,
            })).collect::<Vec<_>>(),
            "rms_mm": f.rms_m * 1e3,
            "out": a.out.display().to_string(),
        }))
    } else {
        for ((s, v), r) in stations.iter().zip(&f.residuals_m) {
            outln!(
                "station {s:>6}: {} views agree within {:.3} mm",
                v.len(),
                r * 1e3
            );
        }
        outln!(
            "rotation centre in the camera: [{:.2}, {:.2}, {:.2}] mm (horizontal RMS {:.3} mm)",
            x[0],
            x[1],
            x[2],
            f.rms_m * 1e3
        );
        if let Some(ax) = f.free_axis {
            outln!(
                "the platform's axis [{:.3}, {:.3}, {:.3}] is not fixed by panning: the point \
                 nearest the camera centre is taken",
                ax[0],
                ax[1],
                ax[2]
            );
        }
        outln!("written to {}", a.out.display());
        Ok(())
    }
}

fn control_centre_cmd(a: ControlCentreArgs) -> anyhow::Result<()> {
    let rows = files::load_with(&a.stations, files::parse_stations_csv)?;
    let mut cal = existing(&a.out)?;
    // Undo what the stations were recorded with, so that the fit starts from raw vision.
    let old = cal.vision;
    let undo = old
        .correction
        .matrix()
        .try_inverse()
        .context("the existing correction cannot be undone")?;
    let stations: Vec<ControlStation> = rows
        .iter()
        .map(|(_, r)| ControlStation {
            rotation_centre_m: r.target_m + undo * (r.rotation_centre_m - r.target_m),
            yaw_rad: r.yaw_rad + old.yaw_offset_rad,
            ..*r
        })
        .collect();
    let fit = match a.fit {
        FitArg::Full => ControlFit::Full,
        FitArg::Offset => ControlFit::Offset,
    };
    let f = control_centre(&stations, fit)
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.stations.display()))?;
    cal.vision.yaw_offset_rad = f.yaw_offset_rad;
    cal.vision.correction = f.correction;
    cal.rotation_centre_body_m = Some(f.mounting.rotation_centre_body_m);
    let rms_ok = (f.rms_m * 1e3).is_finite() && f.rms_m * 1e3 <= MAX_CONTROL_RMS_MM;
    if !rms_ok {
        bail!(
            "{}: the fit leaves {:.1} mm RMS (limit {MAX_CONTROL_RMS_MM} mm): check the units of \
             the columns (yaw in degrees, positions in millimetres); {} not written",
            a.stations.display(),
            f.rms_m * 1e3,
            a.out.display()
        );
    }
    write_checked(
        &a.out,
        &files::calibration_toml(&cal),
        files::parse_calibration,
    )?;
    if let Some(p) = &a.plot {
        let points: Vec<_> = rows
            .iter()
            .zip(&stations)
            .zip(&f.residuals_m)
            .map(|((r, s), e)| (r.0.clone(), (s.truth_m[0], s.truth_m[1]), (e[0], e[1])))
            .collect();
        let t = stations
            .first()
            .map_or((0.0, 0.0), |s| (s.target_m[0], s.target_m[1]));
        super::plot::residual_map(p, "control-centre calibration", &points, t)?;
    }
    let b = f.mounting.rotation_centre_body_m * 1e3;
    let (rho, theta) = f.polar();
    if a.json {
        print_json(&json!({
            "fit": match a.fit { FitArg::Full => "full", FitArg::Offset => "offset" },
            "rotation_centre_body_mm": [b[0], b[1]],
            "rho_mm": rho * 1e3,
            "theta_t_deg": theta.to_degrees(),
            "yaw_offset_deg": f.yaw_offset_rad.to_degrees(),
            "range_scale": f.correction.range_scale,
            "bearing_offset_deg": f.correction.bearing_offset_rad.to_degrees(),
            "stations": rows.iter().zip(f.residuals_m.iter().zip(&f.yaw_residuals_rad)).map(|(r, (e, y))| json!({
                "station": r.0,
                "residual_x_mm": e[0] * 1e3,
                "residual_y_mm": e[1] * 1e3,
                "residual_yaw_deg": y.map(f64::to_degrees),
            })).collect::<Vec<_>>(),
            "rms_mm": f.rms_m * 1e3,
            "out": a.out.display().to_string(),
        }))
    } else {
        for (r, (e, y)) in rows
            .iter()
            .zip(f.residuals_m.iter().zip(&f.yaw_residuals_rad))
        {
            out!(
                "station {:>6}: residual {:+.3}, {:+.3} mm",
                r.0,
                e[0] * 1e3,
                e[1] * 1e3
            );
            match y {
                Some(y) => outln!(", yaw {:+.4}°", y.to_degrees()),
                None => outln!(),
            }
        }
        outln!(
            "rotation centre on the AGV: [{:.2}, {:.2}] mm (ρ_t {:.2} mm, θ_t {:.4}°)",
            b[0],
            b[1],
            rho * 1e3,
            theta.to_degrees()
        );
        outln!(
            "yaw offset {:.5}°, range scale {:.6}, bearing offset {:.5}°; RMS {:.3} mm over {} stations",
            f.yaw_offset_rad.to_degrees(),
            f.correction.range_scale,
            f.correction.bearing_offset_rad.to_degrees(),
            f.rms_m * 1e3,
            rows.len()
        );
        outln!("written to {}", a.out.display());
        Ok(())
    }
}

/// The `vision/pose` messages of a recording, of `camera` (none: the only camera in it), as
/// vibration samples in time order (two cameras' poses are never mixed), and how many frames
/// saw each target id.
fn vision_samples(
    path: &Path,
    camera: Option<u32>,
) -> anyhow::Result<(Vec<VisionSample>, std::collections::BTreeMap<u32, usize>)> {
    use agvloc_bus::topic::{Topic, VisionPoseTopic};
    let reader = agvloc_record::Reader::open(path)?;
    let mut out = Vec::new();
    let mut cameras = std::collections::BTreeSet::new();
    let mut seen = std::collections::BTreeMap::new();
    for m in reader {
        let m = m?;
        if m.channel.topic != VisionPoseTopic::NAME {
            continue;
        }
        let (h, p) = agvloc_bus::dynamic::decode::<VisionPoseTopic>(&m.data).map_err(|e| {
            anyhow::anyhow!(
                "{}: a vision/pose message does not decode: {e}",
                path.display()
            )
        })?;
        cameras.insert(p.camera_id);
        if camera.is_some_and(|c| c != p.camera_id) {
            continue;
        }
        *seen.entry(p.target_id).or_default() += 1;
        out.push(VisionSample {
            t_s: h.t_event_ns as f64 * 1e-9,
            pose: nalgebra::Vector3::new(p.x_m, p.y_m, p.yaw_rad),
            cov: nalgebra::Matrix3::from_row_slice(&p.covariance),
        });
    }
    if camera.is_none() && cameras.len() > 1 {
        bail!(
            "{}: it holds the poses of cameras {cameras:?}: say which with --camera",
            path.display()
        );
    }
    out.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    Ok((out, seen))
}

/// How far from its target the standstill of `f` stood, m, and how far off the target's
/// normal, degrees: the target nearly all its frames saw (`seen`: frames per id; a stray
/// frame matched to another target is one of the outliers the fit leaves out), found in the
/// targets file `targets`.
fn standstill_sight(
    f: &agvloc_fusion::calibration::VibrationFit,
    seen: &std::collections::BTreeMap<u32, usize>,
    targets: &Path,
) -> anyhow::Result<(f64, f64)> {
    let set = agvloc_fusion::files::load_targets(targets)
        .map_err(|e| anyhow::anyhow!("--targets: {e}"))?;
    let total: usize = seen.values().sum();
    let (&id, &n) = seen
        .iter()
        .max_by_key(|(_, n)| **n)
        .ok_or_else(|| anyhow::anyhow!("the recording holds no frames"))?;
    if n * 100 < total * 95 {
        bail!("the standstill's frames saw targets {seen:?} (frames per id): record it with one target in view");
    }
    if id == 0 {
        bail!("the recording's poses say no target (a version-1 recording): --targets cannot place it");
    }
    let placement = set
        .sights()
        .into_iter()
        .find(|p| u32::from(p.id) == id)
        .ok_or_else(|| {
            anyhow::anyhow!(
                "--targets {}: no target {id}, which the frames saw",
                targets.display()
            )
        })?;
    let centre = nalgebra::Vector2::new(f.centre_m[0], f.centre_m[1]);
    let (d, view) = placement.view(&centre);
    // Eq. 11's view-angle term makes the angle matter: a head-on standstill is what the
    // fusion's growth starts from.
    let view_deg = agvloc_fusion::sr_cdkf::wrap(2.0 * view).abs().to_degrees() / 2.0;
    if !(1.0..=30.0).contains(&d) {
        bail!("the AGV stood {d:.2} m from target {id}: a standstill for the vibration is 1–30 m from it (5–7 m is best)");
    }
    Ok((d, view_deg))
}

/// A standstill further off its target's normal than this, degrees, is warned about.
const STANDSTILL_MAX_VIEW_DEG: f64 = 15.0;

fn vibration_cmd(a: VibrationArgs) -> anyhow::Result<()> {
    let (samples, seen) = vision_samples(&a.recording, a.camera)?;
    let f = vibration(&samples).map_err(|e| anyhow::anyhow!("{}: {e}", a.recording.display()))?;
    // A moving AGV is not a vibration: refuse what a standstill cannot explain.
    if f.spread_sd[0].hypot(f.spread_sd[1]) > 0.05 {
        bail!(
            "{}: vision spreads {:.0} mm: the AGV was not standing still (record at standstill)",
            a.recording.display(),
            f.spread_sd[0].hypot(f.spread_sd[1]) * 1e3
        );
    }
    let extra_mm = (f.extra_sd[0].powi(2) + f.extra_sd[1].powi(2)).sqrt() / 2f64.sqrt() * 1e3;
    let extra_deg = f.extra_sd[2].to_degrees();
    let c = f.correlation;
    // The back camera's values are its chain's: `[fusion.back]`, the --back-… flags.
    let (p, section) = if a.camera == Some(1) {
        ("--back-", "[fusion.back]")
    } else {
        ("--", "[fusion]")
    };
    let sight = match &a.targets {
        Some(t) => Some(standstill_sight(&f, &seen, t)?),
        None => None,
    };
    let at_m = sight.map(|(d, _)| d);
    // Off the normal Eq. 11's error is larger than head-on: the growth would start too high.
    let off_normal = sight.is_some_and(|(_, v)| v > STANDSTILL_MAX_VIEW_DEG);
    let mut flags = format!(
        "{p}vision-vibration-mm {extra_mm:.3} {p}vision-vibration-deg {extra_deg:.5} \
         {p}vision-correlation {:.2},{:.3}",
        c.share, c.tau_s
    );
    if let Some(d) = at_m {
        flags += &format!(" {p}vision-vibration-at-m {d:.2}");
    }
    if a.json {
        print_json(&json!({
            "frames": f.frames,
            "interval_s": f.interval_s,
            "spread_sd_mm": [f.spread_sd[0] * 1e3, f.spread_sd[1] * 1e3],
            "spread_sd_deg": f.spread_sd[2].to_degrees(),
            "reported_sd_mm": [f.reported_sd[0] * 1e3, f.reported_sd[1] * 1e3],
            "reported_sd_deg": f.reported_sd[2].to_degrees(),
            "vision_vibration_mm": extra_mm,
            "vision_vibration_deg": extra_deg,
            "vision_vibration_at_m": at_m,
            "standstill_view_deg": sight.map(|(_, v)| v),
            "off_normal": off_normal,
            "autocorrelation": f.autocorrelation,
            "correlation_share": c.share,
            "correlation_tau_s": c.tau_s,
            "outliers": f.outliers,
            "fit_rms": f.fit_rms,
            "poor_fit": f.poor_fit,
            "fusion_flags": flags,
            "fusion_section": section,
        }))
    } else {
        outln!(
            "{} frames, {:.1} ms apart: vision spreads {:.3} / {:.3} mm and {:.5}° (it reports {:.3} / {:.3} mm, {:.5}°)",
            f.frames,
            f.interval_s * 1e3,
            f.spread_sd[0] * 1e3,
            f.spread_sd[1] * 1e3,
            f.spread_sd[2].to_degrees(),
            f.reported_sd[0] * 1e3,
            f.reported_sd[1] * 1e3,
            f.reported_sd[2].to_degrees()
        );
        let ac: Vec<String> = f
            .autocorrelation
            .iter()
            .map(|v| format!("{v:.2}"))
            .collect();
        outln!("autocorrelation at lags 1..{}: {}", ac.len(), ac.join(" "));
        if f.outliers > 0 {
            outln!(
                "{} frames left out as outliers (beyond {} robust σ of the median)",
                f.outliers,
                agvloc_fusion::calibration::OUTLIER_SIGMAS
            );
        }
        if f.poor_fit {
            outln!(
                "warning: the fit is poor (misfit {:.3} RMS over the lags, {} outliers): record \
                 again at standstill, longer, with the target clear",
                f.fit_rms,
                f.outliers
            );
        }
        match sight {
            Some((d, v)) => {
                outln!("the AGV stood {d:.2} m from its target, {v:.1}° off its normal")
            }
            None => outln!(
                "(with --targets it also says how far from its target the AGV stood, \
                 vision_vibration_at_m)"
            ),
        }
        if off_normal {
            outln!(
                "warning: more than {STANDSTILL_MAX_VIEW_DEG}° off the target's normal: the \
                 fusion grows the vibration from a head-on standstill; record again facing it"
            );
        }
        outln!(
            "correlated share {:.2}, time constant {:.3} s; for the fusion node ({section} of \
             agvloc.toml, vision_vibration_mm, vision_vibration_deg, vision_vibration_at_m, \
             vision_correlation):",
            c.share,
            c.tau_s
        );
        outln!("  agvloc fusion {flags}");
        Ok(())
    }
}
