//! The vision input files of docs/design.md §5: `camera.toml` (intrinsics) and `target.toml` (LEDs in
//! the world frame, millimetres). Every error names the file, the line where there is one, and
//! what is wrong.

use crate::calibration::ControlStation;
use crate::camera::Camera;
use crate::pnp::Pose;
use crate::target::{Led, Target, TargetSet};
use crate::vision::Calibration;
use nalgebra::{Rotation3, Vector3};
use serde::de::DeserializeOwned;
use std::path::Path;

/// A file is unreadable or wrong.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    /// The file cannot be read.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: String,
        /// The error (in the message, not repeated as a cause).
        error: std::io::Error,
    },
    /// Not valid TOML, or not the expected keys.
    #[error("{path}:{line}: {message}")]
    Syntax {
        /// The file.
        path: String,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// Valid TOML with unusable values.
    #[error("{path}: {message}")]
    Content {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
}

/// Parses TOML text into `T`; `path` names it in errors, with the line of a syntax error.
pub fn parse_toml<T: DeserializeOwned>(text: &str, path: &str) -> Result<T, FileError> {
    toml::from_str(text).map_err(|e| {
        let line = e.span().map_or(1, |s| {
            text[..s.start.min(text.len())].matches('\n').count() + 1
        });
        FileError::Syntax {
            path: path.to_owned(),
            line,
            message: e.message().to_owned(),
        }
    })
}

/// The largest input file agvloc reads, bytes (its files are kilobytes; a CSV of a thousand
/// stations is 100 kB).
pub const MAX_FILE_BYTES: u64 = 16 << 20;

/// Reads a file as text: a regular file of at most [`MAX_FILE_BYTES`] (not a device, a FIFO or
/// a folder, which would block or never end).
pub fn read(path: &Path) -> Result<String, FileError> {
    let io = |error| FileError::Io {
        path: path.display().to_string(),
        error,
    };
    let meta = std::fs::metadata(path).map_err(io)?;
    if !meta.is_file() {
        return Err(FileError::Content {
            path: path.display().to_string(),
            message: "not a regular file".into(),
        });
    }
    if meta.len() > MAX_FILE_BYTES {
        return Err(FileError::Content {
            path: path.display().to_string(),
            message: format!(
                "{} bytes: agvloc's input files are at most {MAX_FILE_BYTES} bytes",
                meta.len()
            ),
        });
    }
    std::fs::read_to_string(path).map_err(io)
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraFile {
    width: u32,
    height: u32,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    #[serde(default)]
    distortion: [f64; 5],
}

/// Parses a `camera.toml`.
pub fn parse_camera(text: &str, path: &str) -> Result<Camera, FileError> {
    let f: CameraFile = parse_toml(text, path)?;
    let bad = |message: String| FileError::Content {
        path: path.to_owned(),
        message,
    };
    if f.width == 0 || f.height == 0 || f.width > 32768 || f.height > 32768 {
        return Err(bad(format!(
            "image size {}×{} is not usable",
            f.width, f.height
        )));
    }
    for (name, v) in [("fx", f.fx), ("fy", f.fy)] {
        if !(v.is_finite() && v > 1.0) {
            return Err(bad(format!("{name} = {v}: a focal length in pixels, > 1")));
        }
    }
    for (name, v) in [("cx", f.cx), ("cy", f.cy)] {
        if !v.is_finite() {
            return Err(bad(format!("{name} = {v} is not a number")));
        }
    }
    if f.distortion.iter().any(|d| !d.is_finite()) {
        return Err(bad("distortion has a value that is not a number".into()));
    }
    Ok(Camera {
        width: f.width,
        height: f.height,
        fx: f.fx,
        fy: f.fy,
        cx: f.cx,
        cy: f.cy,
        distortion: f.distortion,
    })
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct TargetFile {
    name: String,
    led: Vec<LedEntry>,
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct LedEntry {
    id: u32,
    x_mm: f64,
    y_mm: f64,
    z_mm: f64,
}

/// Parses a `target.toml`.
pub fn parse_target(text: &str, path: &str) -> Result<Target, FileError> {
    let f: TargetFile = parse_toml(text, path)?;
    Target::new(f.name, leds_of(&f.led)).map_err(|e| FileError::Content {
        path: path.to_owned(),
        message: e.to_string(),
    })
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct TargetsFile {
    target: Vec<TargetsEntry>,
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct TargetsEntry {
    id: u32,
    /// The direction the board faces in the world, degrees (for the platform's hand-over).
    facing_deg: Option<f64>,
    /// A `target.toml` (relative to the set's file), or the LEDs given here with a name.
    file: Option<String>,
    name: Option<String>,
    led: Option<Vec<LedEntry>>,
}

fn leds_of(entries: &[LedEntry]) -> Vec<Led> {
    entries
        .iter()
        .map(|l| Led {
            id: l.id,
            position_m: Vector3::new(l.x_mm, l.y_mm, l.z_mm) * 1e-3,
        })
        .collect()
}

/// Parses a `targets.toml` (docs/targets.md): `[[target]]` tables, each with its `id` and either
/// a `file` (a `target.toml`, relative to `path`'s folder) or a `name` and `[[target.led]]`s.
/// Errors name the file, and the target by its id.
pub fn parse_targets(text: &str, path: &str) -> Result<TargetSet, FileError> {
    let f: TargetsFile = parse_toml(text, path)?;
    let content = |message: String| FileError::Content {
        path: path.to_owned(),
        message,
    };
    let base = Path::new(path).parent().unwrap_or(Path::new(""));
    let mut entries = Vec::new();
    for e in &f.target {
        let target = match (&e.file, &e.name, &e.led) {
            (Some(file), None, None) => {
                let p = base.join(file);
                load_target(&p).map_err(|err| {
                    content(format!("target {}: {}: {err}", e.id, p.display()))
                })?
            }
            (None, Some(name), Some(leds)) => Target::new(name.clone(), leds_of(leds))
                .map_err(|err| content(format!("target {} ({name}): {err}", e.id)))?,
            _ => {
                return Err(content(format!(
                    "target {}: give either `file` (a target.toml) or `name` with its `[[target.led]]`s",
                    e.id
                )))
            }
        };
        entries.push((e.id, target));
    }
    let mut set = TargetSet::new(entries).map_err(|err| content(err.to_string()))?;
    for e in &f.target {
        if let Some(deg) = e.facing_deg {
            set.set_facing(e.id, deg.to_radians())
                .map_err(|err| content(err.to_string()))?;
        }
    }
    Ok(set)
}

/// Reads a `targets.toml`, or a single `target.toml` as a set of one (id 1): a file with
/// `[[target]]` tables is a set.
pub fn load_targets(path: &Path) -> Result<TargetSet, FileError> {
    let text = read(path)?;
    let name = path.display().to_string();
    if is_target_set(&text) {
        parse_targets(&text, &name)
    } else {
        parse_target(&text, &name).map(TargetSet::single)
    }
}

/// Whether TOML `text` is a `targets.toml` (it has `[[target]]` tables) rather than one
/// `target.toml`.
pub fn is_target_set(text: &str) -> bool {
    toml::from_str::<toml::Table>(text).is_ok_and(|t| t.contains_key("target"))
}

/// The text of a `targets.toml` for `set`, every target's LEDs given inline.
pub fn targets_toml(set: &TargetSet) -> String {
    let mut s = String::from(
        "# The targets placed in the hall (docs/targets.md): LEDs in the world frame, mm.\n",
    );
    for (k, (id, t)) in set.iter().enumerate() {
        s += &format!("\n[[target]]\nid = {id}\nname = {:?}\n", t.name);
        if let Some(f) = set.facing(k) {
            s += &format!("facing_deg = {:.3}\n", f.to_degrees());
        }
        for l in &t.leds {
            s += &led_toml("[[target.led]]", l);
        }
    }
    s
}

/// One LED as a TOML table `header` (`[[led]]`, `[[target.led]]`), to the micrometre.
fn led_toml(header: &str, l: &Led) -> String {
    format!(
        "{header}\nid = {}\nx_mm = {:.3}\ny_mm = {:.3}\nz_mm = {:.3}\n",
        l.id,
        l.position_m[0] * 1e3,
        l.position_m[1] * 1e3,
        l.position_m[2] * 1e3
    )
}

/// Reads a `camera.toml`.
pub fn load_camera(path: &Path) -> Result<Camera, FileError> {
    load_with(path, parse_camera)
}

/// Reads a `target.toml`.
pub fn load_target(path: &Path) -> Result<Target, FileError> {
    load_with(path, parse_target)
}

/// The text of a `target.toml` for `target`.
pub fn target_toml(target: &Target) -> String {
    let mut s = format!("name = {:?}\n", target.name);
    for l in &target.leds {
        s += "\n";
        s += &led_toml("[[led]]", l);
    }
    s
}

/// The text of a `camera.toml` for `camera`.
pub fn camera_toml(c: &Camera) -> String {
    format!(
        "width = {}\nheight = {}\nfx = {}\nfy = {}\ncx = {}\ncy = {}\ndistortion = [{}, {}, {}, {}, {}]   # k1, k2, p1, p2, k3 (OpenCV order)\n",
        c.width, c.height, c.fx, c.fy, c.cx, c.cy,
        c.distortion[0], c.distortion[1], c.distortion[2], c.distortion[3], c.distortion[4]
    )
}

/// Parses CSV text with a header line into rows of `T` (columns by header name; extra columns
/// are an error, so that a misspelt unit does not pass silently). `path` names it in errors,
/// with the line.
pub fn parse_csv<T: DeserializeOwned>(text: &str, path: &str) -> Result<Vec<T>, FileError> {
    Ok(parse_csv_lines(text, path)?
        .into_iter()
        .map(|(_, r)| r)
        .collect())
}

/// [`parse_csv`], each row with the line of the file it came from.
pub fn parse_csv_lines<T: DeserializeOwned>(
    text: &str,
    path: &str,
) -> Result<Vec<(usize, T)>, FileError> {
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .comment(Some(b'#'))
        .from_reader(text.as_bytes());
    let mut rows = Vec::new();
    let mut records = reader.deserialize();
    loop {
        let line_of = |p: Option<&csv::Position>| {
            p.map_or(1, |p| usize::try_from(p.line()).unwrap_or(usize::MAX))
        };
        let Some(r) = records.next() else { break };
        let at = line_of(Some(records.reader().position()));
        let row: T = r.map_err(|e| {
            let line = line_of(e.position());
            let message = match e.kind() {
                csv::ErrorKind::Deserialize { err, .. } => match err.field() {
                    Some(k) => format!("column {}: {}", k + 1, err.kind()),
                    None => err.kind().to_string(),
                },
                other => format!("{other:?}"),
            };
            FileError::Syntax {
                path: path.to_owned(),
                line,
                message,
            }
        })?;
        rows.push((at.saturating_sub(1).max(2), row));
    }
    if rows.is_empty() {
        return Err(FileError::Content {
            path: path.to_owned(),
            message: "no rows below the header".into(),
        });
    }
    Ok(rows)
}

/// Reads `path` and parses it with `parse` (one of this module's `parse_…`, or
/// `parse_csv::<Row>` for a CSV of rows `Row`).
pub fn load_with<T>(
    path: &Path,
    parse: fn(&str, &str) -> Result<T, FileError>,
) -> Result<T, FileError> {
    parse(&read(path)?, &path.display().to_string())
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct LedRow {
    id: u32,
    x_mm: f64,
    y_mm: f64,
    z_mm: f64,
}

/// LEDs measured by the CMM: CSV `id,x_mm,y_mm,z_mm`.
pub fn parse_leds_csv(text: &str, path: &str) -> Result<Vec<Led>, FileError> {
    Ok(parse_csv::<LedRow>(text, path)?
        .into_iter()
        .map(|l| Led {
            id: l.id,
            position_m: Vector3::new(l.x_mm, l.y_mm, l.z_mm) * 1e-3,
        })
        .collect())
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct BallRow {
    ball: String,
    cmm_x_mm: f64,
    cmm_y_mm: f64,
    cmm_z_mm: f64,
    world_x_mm: f64,
    world_y_mm: f64,
    world_z_mm: f64,
}

/// A ball seat of a target, measured by the CMM and by the laser tracker.
#[derive(Debug, Clone, PartialEq)]
pub struct Ball {
    /// Its name.
    pub name: String,
    /// Its centre in the CMM frame, m.
    pub cmm_m: Vector3<f64>,
    /// Its centre in the world (laser tracker) frame, m.
    pub world_m: Vector3<f64>,
}

/// Ball seats: CSV `ball,cmm_x_mm,cmm_y_mm,cmm_z_mm,world_x_mm,world_y_mm,world_z_mm`.
pub fn parse_balls_csv(text: &str, path: &str) -> Result<Vec<Ball>, FileError> {
    parse_csv_lines::<BallRow>(text, path)?
        .into_iter()
        .map(|(line, b)| {
            let v = [
                b.cmm_x_mm,
                b.cmm_y_mm,
                b.cmm_z_mm,
                b.world_x_mm,
                b.world_y_mm,
                b.world_z_mm,
            ];
            if !v.iter().all(|x| x.is_finite() && x.abs() < 1e9) {
                return Err(FileError::Syntax {
                    path: path.to_owned(),
                    line,
                    message: format!("ball {}: a coordinate is not a finite number of mm", b.ball),
                });
            }
            Ok(Ball {
                name: b.ball,
                cmm_m: Vector3::new(b.cmm_x_mm, b.cmm_y_mm, b.cmm_z_mm) * 1e-3,
                world_m: Vector3::new(b.world_x_mm, b.world_y_mm, b.world_z_mm) * 1e-3,
            })
        })
        .collect()
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct ViewRow {
    station: String,
    rvec_x_rad: f64,
    rvec_y_rad: f64,
    rvec_z_rad: f64,
    tvec_x_mm: f64,
    tvec_y_mm: f64,
    tvec_z_mm: f64,
}

/// Camera poses (world → camera, as `agvloc locate` prints them) grouped by station, in order
/// of first appearance: CSV
/// `station,rvec_x_rad,rvec_y_rad,rvec_z_rad,tvec_x_mm,tvec_y_mm,tvec_z_mm`.
pub fn parse_views_csv(text: &str, path: &str) -> Result<Vec<(String, Vec<Pose>)>, FileError> {
    let mut out: Vec<(String, Vec<Pose>)> = Vec::new();
    for r in parse_csv::<ViewRow>(text, path)? {
        let pose = Pose {
            r: Rotation3::new(Vector3::new(r.rvec_x_rad, r.rvec_y_rad, r.rvec_z_rad)),
            t: Vector3::new(r.tvec_x_mm, r.tvec_y_mm, r.tvec_z_mm) * 1e-3,
        };
        match out.iter_mut().find(|(k, _)| *k == r.station) {
            Some((_, v)) => v.push(pose),
            None => out.push((r.station, vec![pose])),
        }
    }
    Ok(out)
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct StationRow {
    station: String,
    rc_x_mm: f64,
    rc_y_mm: f64,
    agv_yaw_deg: f64,
    target_x_mm: f64,
    target_y_mm: f64,
    truth_x_mm: f64,
    truth_y_mm: f64,
    truth_yaw_deg: Option<f64>,
    #[serde(default)]
    cov_xx_mm2: Option<f64>,
    #[serde(default)]
    cov_xy_mm2: Option<f64>,
    #[serde(default)]
    cov_yy_mm2: Option<f64>,
}

/// Control-centre stations, named: CSV
/// `station,rc_x_mm,rc_y_mm,agv_yaw_deg,target_x_mm,target_y_mm,truth_x_mm,truth_y_mm,truth_yaw_deg`
/// and optionally `cov_xx_mm2,cov_xy_mm2,cov_yy_mm2` (docs/calibration.md). The values are as
/// recorded (with whatever calibration vision had then).
pub fn parse_stations_csv(
    text: &str,
    path: &str,
) -> Result<Vec<(String, ControlStation)>, FileError> {
    Ok(parse_csv::<StationRow>(text, path)?
        .into_iter()
        .map(|r| {
            let cov_m2 = match (r.cov_xx_mm2, r.cov_xy_mm2, r.cov_yy_mm2) {
                (Some(xx), xy, Some(yy)) => {
                    let xy = xy.unwrap_or(0.0);
                    Some(nalgebra::Matrix2::new(xx, xy, xy, yy) * 1e-6)
                }
                _ => None,
            };
            let station = ControlStation {
                rotation_centre_m: nalgebra::Vector2::new(r.rc_x_mm, r.rc_y_mm) * 1e-3,
                yaw_rad: r.agv_yaw_deg.to_radians(),
                target_m: nalgebra::Vector2::new(r.target_x_mm, r.target_y_mm) * 1e-3,
                truth_m: nalgebra::Vector2::new(r.truth_x_mm, r.truth_y_mm) * 1e-3,
                truth_yaw_rad: r.truth_yaw_deg.map(f64::to_radians),
                cov_m2,
            };
            (r.station, station)
        })
        .collect())
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct PathRow {
    t_s: f64,
    x_m: f64,
    y_m: f64,
    yaw_deg: f64,
}

/// Rows a path CSV may have.
pub const MAX_PATH_ROWS: usize = 1_000_000;
/// The longest path a CSV may describe, s (a day).
pub const MAX_PATH_S: f64 = 86_400.0;

/// A path of the AGV's control centre: CSV `t_s,x_m,y_m,yaw_deg` (docs/targets.md), times in
/// order. Returns `(t_s, [x, y, θ])`.
pub fn parse_path_csv(
    text: &str,
    path: &str,
) -> Result<Vec<(f64, nalgebra::Vector3<f64>)>, FileError> {
    let rows = parse_csv_lines::<PathRow>(text, path)?;
    let content = |message: String| FileError::Content {
        path: path.to_owned(),
        message,
    };
    let at = |line: usize, message: String| FileError::Syntax {
        path: path.to_owned(),
        line,
        message,
    };
    if rows.len() < 2 {
        return Err(content(format!(
            "{} row(s): a path needs at least 2",
            rows.len()
        )));
    }
    if rows.len() > MAX_PATH_ROWS {
        return Err(content(format!(
            "{} rows: at most {MAX_PATH_ROWS}",
            rows.len()
        )));
    }
    let mut out = Vec::with_capacity(rows.len());
    for (line, r) in &rows {
        let v = [r.t_s, r.x_m, r.y_m, r.yaw_deg];
        if !v.iter().all(|x| x.is_finite() && x.abs() < 1e7) {
            return Err(at(
                *line,
                "every value must be a number below 10 000 000 in size".into(),
            ));
        }
        if out.last().is_some_and(|(t, _): &(f64, _)| r.t_s < *t) {
            return Err(at(*line, format!("t_s {} goes back in time", r.t_s)));
        }
        out.push((
            r.t_s,
            nalgebra::Vector3::new(r.x_m, r.y_m, r.yaw_deg.to_radians()),
        ));
    }
    let span = out.last().map_or(0.0, |l| l.0) - out[0].0;
    if span > MAX_PATH_S {
        return Err(content(format!(
            "it spans {span:.0} s: at most {MAX_PATH_S:.0} s (a day)"
        )));
    }
    Ok(out)
}

/// The text of a stations CSV ([`parse_stations_csv`] reads it) for `stations`, named 1, 2, …
/// in order, with their covariance (zeros where a station has none).
pub fn stations_csv(stations: &[ControlStation]) -> String {
    let mut s = String::from(
        "station,rc_x_mm,rc_y_mm,agv_yaw_deg,target_x_mm,target_y_mm,truth_x_mm,truth_y_mm,\
         truth_yaw_deg,cov_xx_mm2,cov_xy_mm2,cov_yy_mm2\n",
    );
    for (i, st) in stations.iter().enumerate() {
        let c = st.cov_m2.unwrap_or_else(nalgebra::Matrix2::zeros) * 1e6;
        s += &format!(
            "{},{:.6},{:.6},{:.9},{:.6},{:.6},{:.6},{:.6},{},{:.9},{:.9},{:.9}\n",
            i + 1,
            st.rotation_centre_m[0] * 1e3,
            st.rotation_centre_m[1] * 1e3,
            st.yaw_rad.to_degrees(),
            st.target_m[0] * 1e3,
            st.target_m[1] * 1e3,
            st.truth_m[0] * 1e3,
            st.truth_m[1] * 1e3,
            st.truth_yaw_rad
                .map_or(String::new(), |y| format!("{:.9}", y.to_degrees())),
            c[(0, 0)],
            c[(0, 1)],
            c[(1, 1)],
        );
    }
    s
}

/// `calibration.toml`: what the calibrations of docs/design.md §3.5–3.7 found. Every key is optional;
/// a missing one is neutral (the camera centre as rotation centre, no offsets, no correction).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CalibrationFile {
    /// The vision side: rotation centre in the camera, yaw offset, correction.
    pub vision: Calibration,
    /// The rotation centre on the AGV (body frame of the control centre), m, if calibrated.
    pub rotation_centre_body_m: Option<nalgebra::Vector2<f64>>,
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CalibrationKeys {
    rotation_centre_cam_mm: Option<[f64; 3]>,
    yaw_offset_deg: Option<f64>,
    rotation_centre_body_mm: Option<[f64; 2]>,
    range_scale: Option<f64>,
    bearing_offset_deg: Option<f64>,
}

/// Parses a `calibration.toml`.
pub fn parse_calibration(text: &str, path: &str) -> Result<CalibrationFile, FileError> {
    let k: CalibrationKeys = parse_toml(text, path)?;
    let bad = |message: String| FileError::Content {
        path: path.to_owned(),
        message,
    };
    // Finite and of a physical size: the rotation centre lies within a metre or two of the
    // camera, the AGV is 5.7 m long; anything far beyond is a unit error or a broken fit.
    let finite = |name: &str, v: &[f64], limit: f64| {
        if !v.iter().all(|x| x.is_finite()) {
            Err(bad(format!("{name} has a value that is not a number")))
        } else if v.iter().any(|x| x.abs() > limit) {
            Err(bad(format!(
                "{name} = {v:?}: beyond ±{limit} is not a calibration of this hardware"
            )))
        } else {
            Ok(())
        }
    };
    let mut f = CalibrationFile::default();
    if let Some(v) = k.rotation_centre_cam_mm {
        finite("rotation_centre_cam_mm", &v, 5_000.0)?;
        f.vision.rotation_centre_cam_m = Vector3::from(v) * 1e-3;
    }
    if let Some(v) = k.yaw_offset_deg {
        finite("yaw_offset_deg", &[v], 360.0)?;
        f.vision.yaw_offset_rad = v.to_radians();
    }
    if let Some(v) = k.rotation_centre_body_mm {
        finite("rotation_centre_body_mm", &v, 20_000.0)?;
        f.rotation_centre_body_m = Some(nalgebra::Vector2::from(v) * 1e-3);
    }
    if let Some(v) = k.range_scale {
        if !(v.is_finite() && (0.9..=1.1).contains(&v)) {
            return Err(bad(format!(
                "range_scale = {v}: a correction near 1 (0.9–1.1) is expected"
            )));
        }
        f.vision.correction.range_scale = v;
    }
    if let Some(v) = k.bearing_offset_deg {
        if !(v.is_finite() && v.abs() <= 5.0) {
            return Err(bad(format!(
                "bearing_offset_deg = {v}: a correction within ±5° is expected"
            )));
        }
        f.vision.correction.bearing_offset_rad = v.to_radians();
    }
    Ok(f)
}

/// Reads a `calibration.toml`.
pub fn load_calibration(path: &Path) -> Result<CalibrationFile, FileError> {
    load_with(path, parse_calibration)
}

/// The text of a `calibration.toml`.
pub fn calibration_toml(c: &CalibrationFile) -> String {
    let v = &c.vision;
    let p = v.rotation_centre_cam_m * 1e3;
    let mut s = format!(
        "# agvloc calibration (docs/calibration.md)\n\
         # the platform's rotation centre in the camera frame (calibrate rotation-centre)\n\
         rotation_centre_cam_mm = [{:.4}, {:.4}, {:.4}]\n\
         # AGV yaw = camera yaw - platform angle - yaw_offset_deg (calibrate control-centre)\n\
         yaw_offset_deg = {:.9}\n\
         # vision's distance from the target x range_scale, turned by bearing_offset_deg\n\
         range_scale = {:.10}\n\
         bearing_offset_deg = {:.9}\n",
        p[0],
        p[1],
        p[2],
        v.yaw_offset_rad.to_degrees(),
        v.correction.range_scale,
        v.correction.bearing_offset_rad.to_degrees()
    );
    if let Some(b) = c.rotation_centre_body_m {
        s += &format!(
            "# the rotation centre from the control centre, AGV frame (x forward, y left)\n\
             rotation_centre_body_mm = [{:.4}, {:.4}]\n",
            b[0] * 1e3,
            b[1] * 1e3
        );
    }
    s
}

#[cfg(test)]
mod tests {

    #[test]
    fn a_nan_in_a_ball_names_the_ball_and_its_line() {
        let text = "ball,cmm_x_mm,cmm_y_mm,cmm_z_mm,world_x_mm,world_y_mm,world_z_mm\n\
                    B0,0,0,0,1,1,1\n\
                    B1,NaN,0,0,1,1,1\n";
        let e = parse_balls_csv(text, "balls.csv").unwrap_err().to_string();
        assert!(
            e.starts_with("balls.csv:3:") && e.contains("ball B1"),
            "{e}"
        );
    }

    use super::*;

    #[test]
    fn the_spec_examples_parse_and_round_trip() {
        let c = parse_camera(&camera_toml(&Camera::default()), "camera.toml").unwrap();
        assert_eq!(c, Camera::default());
        let t = Target::default();
        let back = parse_target(&target_toml(&t), "target.toml").unwrap();
        assert_eq!(back.leds.len(), 16);
        for (a, b) in t.leds.iter().zip(&back.leds) {
            assert_eq!(a.id, b.id);
            assert!((a.position_m - b.position_m).norm() < 1e-6);
        }
    }

    #[test]
    fn a_target_set_reads_inline_and_from_files_and_names_its_errors() {
        let dir = crate::scratch::scratch_dir("targets");
        let t1 = Target::default();
        std::fs::write(dir.join("t1.toml"), target_toml(&t1)).unwrap();
        let moved = Target::new(
            "T2".into(),
            t1.leds
                .iter()
                .map(|l| Led {
                    id: l.id,
                    position_m: l.position_m + Vector3::new(0.0, 4.0, 0.0),
                })
                .collect(),
        )
        .unwrap();
        let inline = targets_toml(&TargetSet::new(vec![(2, moved.clone())]).unwrap());
        let body = inline.split_once("[[target]]").unwrap().1;
        let text = format!("[[target]]\nid = 1\nfile = \"t1.toml\"\n\n[[target]]{body}");
        let path = dir.join("targets.toml");
        std::fs::write(&path, &text).unwrap();
        let set = load_targets(&path).unwrap();
        assert_eq!((set.len(), set.id(0), set.id(1)), (2, 1, 2));
        assert_eq!(set.get(0).unwrap().name, "T1");
        assert!((set.get(1).unwrap().centre_m - moved.centre_m).norm() < 1e-6);
        // Written and read back whole.
        let back = parse_targets(&targets_toml(&set), "x/targets.toml").unwrap();
        assert_eq!(back.len(), 2);
        // A facing for the hand-over: read, checked against the board, written back.
        let faced = "[[target]]\nid = 1\nfile = \"t1.toml\"\nfacing_deg = 180\n".to_string();
        let set = parse_targets(&faced, &dir.join("f.toml").display().to_string()).unwrap();
        assert!((set.facing(0).unwrap().abs() - std::f64::consts::PI).abs() < 1e-12);
        let again = parse_targets(&targets_toml(&set), "x/targets.toml").unwrap();
        assert_eq!(again.facing(0), set.facing(0));
        let e = parse_targets(
            &faced.replace("180", "90"),
            &dir.join("f.toml").display().to_string(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("off the normal"), "{e}");
        // A single target.toml is a set of one, id 1.
        let one = load_targets(&dir.join("t1.toml")).unwrap();
        assert_eq!((one.len(), one.id(0)), (1, 1));
        // Errors: a missing file, both forms at once, a bad LED, a duplicate id.
        let p = path.display().to_string();
        let e = parse_targets("[[target]]\nid = 3\nfile = \"none.toml\"\n", &p).unwrap_err();
        assert!(
            e.to_string().contains("target 3") && e.to_string().contains("none.toml"),
            "{e}"
        );
        let e = parse_targets("[[target]]\nid = 3\nfile = \"t1.toml\"\nname = \"X\"\n", &p)
            .unwrap_err();
        assert!(e.to_string().contains("either `file`"), "{e}");
        let e = parse_targets(
            &format!("{text}\n[[target]]\nid = 2\nfile = \"t1.toml\"\n"),
            &p,
        )
        .unwrap_err();
        assert!(e.to_string().contains("appears twice"), "{e}");
        let e = parse_targets(
            "[[target]]\nid = 4\nname = \"B\"\n[[target.led]]\nid = 0\nx_mm = nan\ny_mm = 0\nz_mm = 0\n",
            &p,
        )
        .unwrap_err();
        assert!(e.to_string().contains("target 4 (B)"), "{e}");
        let e = parse_targets("[[target]]\nid = 4\nnmae = \"B\"\n", &p).unwrap_err();
        assert!(matches!(e, FileError::Syntax { line: 3, .. }), "{e}");
    }

    #[test]
    fn stations_round_trip_through_their_csv() {
        let v = nalgebra::Vector2::new;
        let a = ControlStation {
            rotation_centre_m: v(6.123456, -1.5),
            yaw_rad: 3.0,
            target_m: v(0.0, 0.25),
            truth_m: v(3.3, -1.45),
            truth_yaw_rad: Some(-3.1),
            cov_m2: Some(nalgebra::Matrix2::new(4e-6, 1e-7, 1e-7, 1e-6)),
        };
        let b = ControlStation {
            truth_yaw_rad: None,
            ..a
        };
        let back = parse_stations_csv(&stations_csv(&[a, b]), "s.csv").unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!((back[0].0.as_str(), back[1].0.as_str()), ("1", "2"));
        for ((_, got), want) in back.iter().zip([a, b]) {
            // Written to the micrometre (positions) and the nano-degree (yaw).
            assert!((got.rotation_centre_m - want.rotation_centre_m).norm() < 1e-9);
            assert!((got.truth_m - want.truth_m).norm() < 1e-9);
            assert!((got.target_m - want.target_m).norm() < 1e-9);
            assert!((got.yaw_rad - want.yaw_rad).abs() < 1e-10);
            match (got.truth_yaw_rad, want.truth_yaw_rad) {
                (Some(g), Some(w)) => assert!((g - w).abs() < 1e-10),
                (g, w) => assert_eq!(g, w),
            }
            let (g, w) = (got.cov_m2.unwrap(), want.cov_m2.unwrap());
            assert!((g - w).norm() < 1e-14);
        }
    }

    #[test]
    fn errors_name_the_file_the_line_and_the_problem() {
        let e = parse_camera("width = 2560\nheight = \"big\"\n", "cam.toml").unwrap_err();
        let s = e.to_string();
        assert!(s.starts_with("cam.toml:2:"), "{s}");
        let e = parse_camera(
            "width = 2560\nheight = 2048\nfx = -1\nfy = 3826\ncx = 1\ncy = 1\n",
            "cam.toml",
        )
        .unwrap_err();
        assert!(e.to_string().contains("fx = -1"), "{e}");
        let e = parse_target(
            "name = \"T\"\n[[led]]\nid = 0\nx_mm = 0\ny_mm = 0\n",
            "t.toml",
        )
        .unwrap_err();
        assert!(e.to_string().contains("z_mm"), "{e}");
        let two = "name = \"T\"\n[[led]]\nid = 0\nx_mm = 0.0\ny_mm = 0.0\nz_mm = 0.0\n\
                   [[led]]\nid = 0\nx_mm = 1.0\ny_mm = 0.0\nz_mm = 0.0\n";
        let e = parse_target(two, "t.toml").unwrap_err();
        assert!(e.to_string().contains("t.toml"), "{e}");
        assert!(matches!(
            load_camera(Path::new("/nonexistent/camera.toml")),
            Err(FileError::Io { .. })
        ));
        // A device or a folder is refused before a byte is read (/dev/zero never ends).
        for p in ["/dev/zero", "/tmp"] {
            let e = parse_targets(&format!("[[target]]\nid = 1\nfile = \"{p}\"\n"), "t.toml")
                .unwrap_err();
            assert!(e.to_string().contains("not a regular file"), "{e}");
        }
    }

    #[test]
    fn calibration_files_round_trip_and_name_their_errors() {
        let mut c = CalibrationFile::default();
        c.vision.rotation_centre_cam_m = Vector3::new(0.012, -0.1, -0.085);
        c.vision.yaw_offset_rad = 0.0021;
        c.vision.correction.range_scale = 1.000_213;
        c.vision.correction.bearing_offset_rad = -7.5e-5;
        c.rotation_centre_body_m = Some(nalgebra::Vector2::new(2.8312, -0.0154));
        let back = parse_calibration(&calibration_toml(&c), "c.toml").unwrap();
        assert!((back.vision.rotation_centre_cam_m - c.vision.rotation_centre_cam_m).norm() < 1e-9);
        assert!((back.vision.yaw_offset_rad - 0.0021).abs() < 1e-9);
        assert!((back.vision.correction.range_scale - 1.000_213).abs() < 1e-9);
        assert!((back.vision.correction.bearing_offset_rad + 7.5e-5).abs() < 1e-9);
        assert!(
            (back.rotation_centre_body_m.unwrap() - c.rotation_centre_body_m.unwrap()).norm()
                < 1e-9
        );
        assert_eq!(
            parse_calibration("", "c.toml").unwrap(),
            CalibrationFile::default()
        );
        let e = parse_calibration("rotation_centre_cam_mm = [1e300, 0.0, 0.0]\n", "c.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("rotation_centre_cam_mm") && e.contains("beyond"),
            "{e}"
        );
        let e = parse_calibration("range_scale = 1.5\n", "c.toml").unwrap_err();
        assert!(
            e.to_string().starts_with("c.toml: range_scale = 1.5"),
            "{e}"
        );
        let e = parse_calibration("\nyaw_offset = 1\n", "c.toml").unwrap_err();
        assert!(e.to_string().starts_with("c.toml:2:"), "{e}");
    }

    #[derive(Debug, serde::Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Row {
        id: u32,
        x_mm: f64,
        note: Option<f64>,
    }

    proptest::proptest! {
        /// Whatever the text, parsing says yes or says what is wrong: it never panics.
        #[test]
        fn any_text_is_parsed_or_refused(text in "\\PC{0,200}", csv in "[a-z_,0-9. \\n#-]{0,200}") {
            let _ = parse_calibration(&text, "c.toml");
            let _ = parse_camera(&text, "camera.toml");
            let _ = parse_target(&text, "target.toml");
            let _ = parse_targets(&text, "/nonexistent/targets.toml");
            let _ = parse_csv::<Row>(&csv, "r.csv");
            let _ = parse_csv::<Row>(&format!("id,x_mm,note\n{csv}"), "r.csv");
            let _ = parse_path_csv(&format!("t_s,x_m,y_m,yaw_deg\n{csv}"), "p.csv");
        }
    }

    #[test]
    fn a_path_reads_in_time_order_and_bad_ones_are_refused() {
        let p = parse_path_csv("t_s,x_m,y_m,yaw_deg\n0,1,2,90\n0.5,1.1,2,90\n", "p.csv").unwrap();
        assert_eq!(p.len(), 2);
        assert!((p[1].1[2] - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        for (text, says) in [
            ("t_s,x_m,y_m,yaw_deg\n0,1,2,90\n", "at least 2"),
            ("t_s,x_m,y_m,yaw_deg\n1,1,2,90\n0,1,2,90\n", "back in time"),
            ("t_s,x_m,y_m,yaw_deg\n0,1,2,90\n1,nan,2,90\n", "p.csv:3"),
            (
                "t_s,x_m,y_m,yaw_deg,speed\n0,1,2,90,1\n1,1,2,90,1\n",
                "p.csv",
            ),
            ("t_s,x_m,y_m\n0,1,2\n1,1,2\n", "p.csv"),
            ("t_s,x_m,y_m,yaw_deg\n0,1,2,90\n100000,1,2,90\n", "a day"),
        ] {
            let e = parse_path_csv(text, "p.csv").unwrap_err().to_string();
            assert!(e.contains(says) && e.contains("p.csv"), "{text}: {e}");
        }
    }

    #[test]
    fn csv_rows_parse_by_header_and_errors_give_the_line() {
        let rows: Vec<Row> =
            parse_csv("# LEDs\nid, x_mm, note\n1, 2.5,\n2, -1, 3\n", "l.csv").unwrap();
        assert_eq!(
            rows,
            vec![
                Row {
                    id: 1,
                    x_mm: 2.5,
                    note: None
                },
                Row {
                    id: 2,
                    x_mm: -1.0,
                    note: Some(3.0)
                }
            ]
        );
        let e = parse_csv::<Row>("id,x_mm,note\n1,2,\n2,two,\n", "l.csv").unwrap_err();
        assert!(e.to_string().starts_with("l.csv:3: column 2"), "{e}");
        let e = parse_csv::<Row>("id,x_m,note\n1,2,\n", "l.csv").unwrap_err();
        assert!(e.to_string().contains("x_m"), "{e}");
        let e = parse_csv::<Row>("id,x_mm,note\n", "l.csv").unwrap_err();
        assert!(e.to_string().contains("no rows"), "{e}");
        let e = parse_csv::<Row>("id,x_mm,note\n1,2\n", "l.csv").unwrap_err();
        assert!(e.to_string().starts_with("l.csv:2:"), "{e}");
    }
}
