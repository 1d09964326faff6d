//! The vision commands: `agvloc render` (LED frames of the target seen from a pose),
//! `agvloc locate` (one image → blobs, correspondence, camera pose) and `agvloc bench vision`.

use super::print_json;
use agvloc_fusion::blobs::{detect, detect_in, Blob, Image, Window};
use agvloc_fusion::camera::Camera;
use agvloc_fusion::files;
use agvloc_fusion::pnp::{epnp, epnp_n1, refine, solve_pnp, Pose};
use agvloc_fusion::target::{Target, TargetSet};
use agvloc_fusion::vision::{
    correspond, locate, locate_set, paper_covariance, rotation_centre_pose, Calibration,
    Correspondence, Rejected, VisionConfig,
};
#[cfg(feature = "sim")]
use agvloc_mocks::render::{render, render_targets, RenderConfig};
use anyhow::{bail, Context};
use nalgebra::{Vector2, Vector3};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The camera and target files (built-in defaults when not given).
#[derive(Debug, clap::Args)]
pub struct Setup {
    /// camera.toml (default: docs/design.md §5's 2560×2048, f = 3826 px camera).
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// target.toml, or a targets.toml of several (docs/targets.md; default: the reference
    /// target T1 at the world origin facing +x).
    #[arg(long)]
    pub target: Option<PathBuf>,
}

impl Setup {
    /// The camera and the targets (a `target.toml` is a set of one, id 1).
    pub fn load_set(&self) -> anyhow::Result<(Camera, TargetSet)> {
        let camera = match &self.camera {
            Some(p) => files::load_camera(p)?,
            None => Camera::default(),
        };
        let targets = match &self.target {
            Some(p) => files::load_targets(p)?,
            None => TargetSet::single(Target::default()),
        };
        Ok((camera, targets))
    }

    /// The camera and the one target of a command that works with one.
    pub fn load(&self) -> anyhow::Result<(Camera, Target)> {
        let (camera, set) = self.load_set()?;
        match set.targets() {
            [one] => Ok((camera, one.clone())),
            many => bail!(
                "--target {}: {} targets; this command works with one (give a target.toml)",
                self.target.as_deref().unwrap_or(Path::new("")).display(),
                many.len()
            ),
        }
    }
}

/// Where the camera is, for `render` and `bench vision`.
#[derive(Debug, clap::Args)]
pub struct ViewArgs {
    /// The camera's centre and direction: X_MM,Y_MM,Z_MM,YAW_DEG[,PITCH_DEG[,ROLL_DEG]]
    /// (world frame; yaw of the optical axis from +x, pitch up, roll about the axis).
    #[arg(long, conflicts_with = "view")]
    pose: Option<String>,
    /// Or: the camera DISTANCE_M from the target's centre, BEARING_DEG off its normal,
    /// looking at it, rolled ROLL_DEG: DISTANCE_M,BEARING_DEG[,ROLL_DEG].
    #[arg(long, default_value = "6,20,5")]
    view: String,
}

#[cfg(feature = "sim")]
fn numbers(s: &str, what: &str, min: usize, max: usize) -> anyhow::Result<Vec<f64>> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("{what} `{s}`: comma-separated numbers"))?;
    if v.len() < min || v.len() > max || v.iter().any(|x| !x.is_finite()) {
        bail!("{what} `{s}`: {min} to {max} finite numbers");
    }
    Ok(v)
}

#[cfg(feature = "sim")]
impl ViewArgs {
    pub(crate) fn pose(&self, target: &Target) -> anyhow::Result<Pose> {
        if let Some(p) = &self.pose {
            let v = numbers(p, "--pose", 4, 6)?;
            let c = Vector3::new(v[0], v[1], v[2]) * 1e-3;
            let get = |i: usize| v.get(i).copied().unwrap_or(0.0).to_radians();
            return Ok(Pose::looking(c, get(3), get(4), get(5)));
        }
        parse_view(&self.view, target)
    }
}

/// A `--view DISTANCE_M,BEARING_DEG[,ROLL_DEG]` of `target`.
#[cfg(feature = "sim")]
pub fn parse_view(s: &str, target: &Target) -> anyhow::Result<Pose> {
    let v = numbers(s, "--view", 2, 3)?;
    if !(0.5..=100.0).contains(&v[0]) {
        bail!("--view: distance {} m is not between 0.5 and 100 m", v[0]);
    }
    Ok(view_pose(
        target,
        v[0],
        v[1].to_radians(),
        v.get(2).copied().unwrap_or(0.0).to_radians(),
    ))
}

/// The camera `d` m from the target's centre at `bearing` off its normal, looking at it.
#[cfg(feature = "sim")]
pub fn view_pose(target: &Target, d: f64, bearing: f64, roll: f64) -> Pose {
    let n = target.normal;
    let dir = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), bearing) * n;
    let c = target.centre_m + dir * d;
    let to = target.centre_m - c;
    Pose::looking(c, to[1].atan2(to[0]), (to[2] / to.norm()).asin(), roll)
}

/// Options of `agvloc render`.
#[cfg(feature = "sim")]
#[derive(Debug, clap::Args)]
pub struct RenderArgs {
    #[command(flatten)]
    setup: Setup,
    #[command(flatten)]
    view: ViewArgs,
    /// The PNG to write (Mono8).
    #[arg(long)]
    out: PathBuf,
    /// Seed of the noise, the jitter and the spurious lights.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// LED ids hidden (occlusion), comma-separated.
    #[arg(long, value_delimiter = ',')]
    occlude: Vec<u32>,
    /// Streaked reflections of this many LEDs below the target.
    #[arg(long, default_value_t = 0)]
    reflections: usize,
    /// Round spurious lights anywhere in the image.
    #[arg(long, default_value_t = 0)]
    lamps: usize,
    /// Dust attenuation factor (1 clean, 0.5 half the light).
    #[arg(value_parser = super::args::non_negative_f64, long, default_value_t = 1.0)]
    dust: f64,
    /// Vibration jitter of the whole image, σ in px.
    #[arg(value_parser = super::args::non_negative_f64, long, default_value_t = 0.1)]
    jitter_px: f64,
    /// With a targets.toml: the id of the target `--view` is taken from (default: the first).
    /// Every target of the set is drawn where the camera sees it.
    #[arg(long, value_name = "ID")]
    view_target: Option<u32>,
    /// Print the truth (each LED's image centre, the spurious spots) as one JSON object.
    #[arg(long)]
    json: bool,
}

/// Runs `agvloc render`.
#[cfg(feature = "sim")]
pub fn render_cmd(a: RenderArgs) -> anyhow::Result<()> {
    let (camera, set) = a.setup.load_set()?;
    let viewed = match a.view_target {
        Some(id) => set.index_of(id).with_context(|| {
            format!(
                "--view-target {id}: no such target (the set has {})",
                set.iter()
                    .map(|(i, _)| i.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })?,
        None => 0,
    };
    let target = set.get(viewed).context("an empty target set")?;
    let pose = a.view.pose(target)?;
    if !(0.0..=1.0).contains(&a.dust) || !(0.0..=10.0).contains(&a.jitter_px) {
        bail!("--dust must be in 0..1 and --jitter-px in 0..10");
    }
    let config = RenderConfig {
        seed: a.seed,
        occluded: a.occlude.clone(),
        reflections: a.reflections,
        lamps: a.lamps,
        dust: a.dust,
        jitter_px: a.jitter_px,
        ..RenderConfig::default()
    };
    let all: Vec<&Target> = set.targets().iter().collect();
    let f = render_targets(&camera, &all, &pose, &config);
    image::GrayImage::from_raw(f.width as u32, f.height as u32, f.pixels)
        .context("frame buffer")?
        .save(&a.out)
        .with_context(|| format!("cannot write {}", a.out.display()))?;
    let truth = json!({
        "out": a.out.display().to_string(),
        "width": f.width,
        "height": f.height,
        "camera_in_world": camera_json(&pose),
        "camera": {
            "fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy,
            "distortion": camera.distortion,
        },
        "target": target.leds.iter().map(|l| json!({
            "id": l.id, "x_mm": l.position_m[0] * 1e3, "y_mm": l.position_m[1] * 1e3, "z_mm": l.position_m[2] * 1e3,
        })).collect::<Vec<_>>(),
        "view_target_id": set.id(viewed),
        "leds": f.leds.iter().zip(&f.led_targets).map(|((id, p), k)| json!({
            "id": id, "target_id": set.id(*k), "u": p[0], "v": p[1],
        })).collect::<Vec<_>>(),
        "spurious": f.spurious.iter().map(|p| json!({"u": p[0], "v": p[1]})).collect::<Vec<_>>(),
    });
    if a.json {
        print_json(&truth)
    } else {
        outln!(
            "wrote {} ({}×{}): {} LEDs visible, {} spurious spots",
            a.out.display(),
            f.width,
            f.height,
            f.leds.len(),
            f.spurious.len()
        );
        Ok(())
    }
}

fn camera_json(pose: &Pose) -> Value {
    let c = pose.camera_centre();
    json!({
        "x_mm": c[0] * 1e3, "y_mm": c[1] * 1e3, "z_mm": c[2] * 1e3,
        "yaw_deg": pose.optical_axis_yaw().to_degrees(),
    })
}

/// How the vision covariance is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CovarianceModel {
    /// From the PnP Jacobian and the residuals, per frame (docs/design.md §3.3).
    Analytic,
    /// The paper's ellipse model, Eq. 10–11 (fitted to its hardware).
    Paper,
}

/// Options of `agvloc locate`.
#[derive(Debug, clap::Args)]
pub struct LocateArgs {
    /// The image (PNG, Mono8 or Mono16).
    #[arg(long)]
    image: PathBuf,
    #[command(flatten)]
    setup: Setup,
    /// The platform's angle at the exposure, degrees.
    #[arg(value_parser = super::args::angle_deg, long, default_value_t = 0.0)]
    platform_deg: f64,
    /// calibration.toml (`agvloc calibrate …`, docs/calibration.md): the rotation centre in the
    /// camera, the yaw offset and the vision correction (default: the camera centre, none).
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// The covariance of the rotation-centre pose.
    #[arg(long, value_enum, default_value_t = CovarianceModel::Analytic)]
    covariance: CovarianceModel,
    /// Write a PNG with the blobs, their LED ids and the reprojected LEDs.
    #[arg(long)]
    annotate: Option<PathBuf>,
    /// Print one JSON object (docs/design.md §5's contract).
    #[arg(long)]
    json: bool,
}

/// A frame read from a file.
pub enum Frame {
    /// 8 bits.
    Mono8(usize, usize, Vec<u8>),
    /// 16 bits.
    Mono16(usize, usize, Vec<u16>),
}

/// Reads a PNG (or other format the `image` crate reads) as a camera frame.
pub fn read_frame(path: &Path, camera: &Camera) -> anyhow::Result<Frame> {
    // The size first, from the header: a frame larger than the camera's is refused before a
    // byte of it is decoded (a crafted PNG may claim gigapixels).
    let (w, h) = image::io::Reader::open(path)
        .and_then(|r| r.with_guessed_format())
        .map_err(image::ImageError::IoError)
        .and_then(|r| r.into_dimensions())
        .with_context(|| format!("cannot read the image {}", path.display()))?;
    if (w, h) != (camera.width, camera.height) {
        bail!(
            "{} is {w}×{h}, but the camera is {}×{}",
            path.display(),
            camera.width,
            camera.height
        );
    }
    let img =
        image::open(path).with_context(|| format!("cannot read the image {}", path.display()))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    if (w, h) != (camera.width as usize, camera.height as usize) {
        bail!(
            "{} is {w}×{h}, but the camera is {}×{}",
            path.display(),
            camera.width,
            camera.height
        );
    }
    Ok(match img {
        image::DynamicImage::ImageLuma8(g) => Frame::Mono8(w, h, g.into_raw()),
        image::DynamicImage::ImageLuma16(g) => Frame::Mono16(w, h, g.into_raw()),
        other => {
            tracing::warn!("{} is not a grey image: converted to Mono8", path.display());
            Frame::Mono8(w, h, other.to_luma8().into_raw())
        }
    })
}

/// Runs `agvloc locate`.
pub fn locate_cmd(a: LocateArgs) -> anyhow::Result<()> {
    let (camera, set) = a.setup.load_set()?;
    let calibration = match &a.calibration {
        Some(p) => files::load_calibration(p)?.vision,
        None => Calibration::default(),
    };
    if !a.platform_deg.is_finite() {
        bail!("--platform-deg is not a number");
    }
    let frame = read_frame(&a.image, &camera)?;
    let mut config = VisionConfig::default();
    let located = match &frame {
        Frame::Mono8(w, h, d) => locate_set(&camera, &set, &Image::new(*w, *h, d)?, None, &config),
        Frame::Mono16(w, h, d) => {
            config.detector = config.detector.for_mono16();
            locate_set(&camera, &set, &Image::new(*w, *h, d)?, None, &config)
        }
    };
    let c = located
        .correspondence
        .as_ref()
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.image.display()))?;
    let target = set.get(located.target).context("the target matched")?;
    let target_id = set.id(located.target);
    if let Some(out) = &a.annotate {
        annotate(&frame, &camera, target, &located.blobs, c, out)?;
    }
    let platform = a.platform_deg.to_radians();
    let (rc, mut cov) = rotation_centre_pose(
        &c.solution,
        platform,
        0.01f64.to_radians() / 12f64.sqrt(),
        &calibration,
        &target.centre_m.xy(),
    );
    if a.covariance == CovarianceModel::Paper {
        let los = Vector2::new(rc[0], rc[1]) - target.centre_m.fixed_rows::<2>(0);
        let alpha = agvloc_fusion::sr_cdkf::wrap(
            los[1].atan2(los[0]) - target.normal[1].atan2(target.normal[0]),
        );
        let p = paper_covariance(los.norm(), alpha, los[1].atan2(los[0]));
        cov.fixed_view_mut::<2, 2>(0, 0).copy_from(&p);
        cov[(0, 2)] = 0.0;
        cov[(1, 2)] = 0.0;
        cov[(2, 0)] = 0.0;
        cov[(2, 1)] = 0.0;
    }
    let mut led_ids: Vec<Value> = vec![Value::Null; located.blobs.len()];
    for &(led, blob) in &c.pairs {
        led_ids[blob] = json!(target.leds[led].id);
    }
    let t = c.solution.pose.t;
    let v = json!({
        "blobs": located.blobs.iter().map(|b| json!({
            "u": b.centre[0], "v": b.centre[1], "pixels": b.pixels, "peak": b.peak,
        })).collect::<Vec<_>>(),
        "matched": c.pairs.len(),
        "target_id": target_id,
        "target_name": target.name,
        "led_ids": led_ids,
        "method": c.method.name(),
        "rejected": c.rejected.iter().map(|(i, r)| json!({
            "id": target.leds[*i].id,
            "reason": match r { Rejected::NotFound => "no blob near its reprojection", Rejected::Taken => "its blob fits another LED better" },
        })).collect::<Vec<_>>(),
        "rvec": c.solution.pose.rvec().as_slice(),
        "tvec_mm": [t[0] * 1e3, t[1] * 1e3, t[2] * 1e3],
        "camera_in_world": camera_json(&c.solution.pose),
        "rotation_centre": {
            "x_mm": rc[0] * 1e3, "y_mm": rc[1] * 1e3, "agv_yaw_deg": rc[2].to_degrees(),
            "sd_x_mm": cov[(0, 0)].sqrt() * 1e3, "sd_y_mm": cov[(1, 1)].sqrt() * 1e3,
            "sd_yaw_deg": cov[(2, 2)].sqrt().to_degrees(),
            "cov_xx_mm2": cov[(0, 0)] * 1e6, "cov_xy_mm2": cov[(0, 1)] * 1e6, "cov_yy_mm2": cov[(1, 1)] * 1e6,
            "target_x_mm": target.centre_m[0] * 1e3, "target_y_mm": target.centre_m[1] * 1e3,
            "covariance_model": match a.covariance { CovarianceModel::Analytic => "analytic", CovarianceModel::Paper => "paper" },
        },
        "reprojection_rms_px": c.solution.rms_px,
        "timing_us": {"detect": located.timing_us.0, "match": located.timing_us.1, "pnp": located.timing_us.2},
    });
    if a.json {
        print_json(&v)
    } else {
        let cw = c.solution.pose.camera_centre();
        outln!(
            "{} blobs, {} LEDs of target {target_id} ({}) matched ({}), reprojection {:.3} px RMS",
            located.blobs.len(),
            c.pairs.len(),
            target.name,
            c.method.name(),
            c.solution.rms_px
        );
        outln!(
            "camera at x {:.1} mm, y {:.1} mm, z {:.1} mm, optical axis yaw {:.4}°",
            cw[0] * 1e3,
            cw[1] * 1e3,
            cw[2] * 1e3,
            c.solution.pose.optical_axis_yaw().to_degrees()
        );
        outln!(
            "rotation centre x {:.1} mm, y {:.1} mm, AGV yaw {:.4}° (σ {:.2} mm, {:.2} mm, {:.4}°)",
            rc[0] * 1e3,
            rc[1] * 1e3,
            rc[2].to_degrees(),
            cov[(0, 0)].sqrt() * 1e3,
            cov[(1, 1)].sqrt() * 1e3,
            cov[(2, 2)].sqrt().to_degrees()
        );
        for (i, r) in &c.rejected {
            outln!("LED {} not used: {r:?}", target.leds[*i].id);
        }
        Ok(())
    }
}

fn annotate(
    frame: &Frame,
    camera: &Camera,
    target: &Target,
    blobs: &[Blob],
    c: &Correspondence,
    out: &Path,
) -> anyhow::Result<()> {
    use plotters::prelude::*;
    super::plot::register_font()?;
    let (w, h, grey): (usize, usize, Vec<u8>) = match frame {
        Frame::Mono8(w, h, d) => (*w, *h, d.clone()),
        Frame::Mono16(w, h, d) => (*w, *h, d.iter().map(|v| (v >> 8) as u8).collect()),
    };
    let mut rgb: Vec<u8> = grey.iter().flat_map(|&g| [g, g, g]).collect();
    {
        let e = |x: String| anyhow::anyhow!("cannot draw {}: {x}", out.display());
        let root = BitMapBackend::with_buffer(&mut rgb, (w as u32, h as u32)).into_drawing_area();
        let px = |p: &Vector2<f64>| (p[0].round() as i32, p[1].round() as i32);
        let mut used = vec![None; blobs.len()];
        for &(led, blob) in &c.pairs {
            used[blob] = Some(target.leds[led].id);
        }
        for (b, id) in blobs.iter().zip(&used) {
            let colour = if id.is_some() { GREEN } else { YELLOW };
            root.draw(&Circle::new(px(&b.centre), 12, colour.stroke_width(2)))
                .map_err(|x| e(format!("{x:?}")))?;
            if let Some(id) = id {
                let (x, y) = px(&b.centre);
                root.draw(&Text::new(
                    format!("{id}"),
                    (x + 14, y - 14),
                    ("sans-serif", 22).into_font().color(&GREEN),
                ))
                .map_err(|x| e(format!("{x:?}")))?;
            }
        }
        for l in &target.leds {
            if let Some(p) = camera.project(&c.solution.pose.to_camera(&l.position_m)) {
                let (x, y) = px(&p);
                for (a, b) in [((x - 6, y), (x + 6, y)), ((x, y - 6), (x, y + 6))] {
                    root.draw(&PathElement::new(vec![a, b], RED.stroke_width(1)))
                        .map_err(|x| e(format!("{x:?}")))?;
                }
            }
        }
        root.present().map_err(|x| e(format!("{x:?}")))?;
    }
    image::RgbImage::from_raw(w as u32, h as u32, rgb)
        .context("annotation buffer")?
        .save(out)
        .with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}

/// Options of `agvloc bench vision`.
#[derive(Debug, clap::Args)]
pub struct VisionBenchArgs {
    /// A frame to time (default: one rendered from --view).
    #[arg(long)]
    image: Option<PathBuf>,
    #[command(flatten)]
    setup: Setup,
    #[command(flatten)]
    view: ViewArgs,
    /// Repetitions of each stage.
    #[arg(long, default_value_t = 200)]
    iterations: u32,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Median, min and max of timings.
pub(crate) fn stats(mut v: Vec<f64>) -> Value {
    v.sort_by(f64::total_cmp);
    let median = if v.is_empty() { 0.0 } else { v[v.len() / 2] };
    json!({"median": median, "min": v.first().copied().unwrap_or(0.0), "max": v.last().copied().unwrap_or(0.0)})
}

/// `n` timings of `f`, µs.
pub(crate) fn time<T>(n: u32, mut f: impl FnMut() -> T) -> Vec<f64> {
    (0..n)
        .map(|_| {
            let t = Instant::now();
            std::hint::black_box(f());
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect()
}

/// Runs `agvloc bench vision` (pin it to one core: `taskset -c 1 agvloc bench vision`).
pub fn bench_vision(a: VisionBenchArgs) -> anyhow::Result<()> {
    let (camera, target) = a.setup.load()?;
    let (w, h, pixels) = match &a.image {
        Some(p) => match read_frame(p, &camera)? {
            Frame::Mono8(w, h, d) => (w, h, d),
            Frame::Mono16(..) => bail!("bench vision times Mono8 frames"),
        },
        #[cfg(feature = "sim")]
        None => {
            let pose = a.view.pose(&target)?;
            let f = render(&camera, &target, &pose, &RenderConfig::default());
            (f.width, f.height, f.pixels)
        }
        #[cfg(not(feature = "sim"))]
        None => bail!("this build has no renderer (feature `sim`): give --image FRAME.png"),
    };
    let n = a.iterations.max(1);
    let config = VisionConfig::default();
    let img = Image::new(w, h, &pixels)?;
    let blobs = detect(&img, &config.detector);
    let c = correspond(&camera, &target, &blobs, None, &config)
        .map_err(|e| anyhow::anyhow!("the frame gives no pose: {e}"))?;
    let windows: Vec<Window> = blobs
        .iter()
        .filter_map(|b| Window::around(b.centre, 12.0, w, h))
        .collect();
    let world: Vec<Vector3<f64>> = c
        .pairs
        .iter()
        .map(|&(i, _)| target.leds[i].position_m)
        .collect();
    let px: Vec<Vector2<f64>> = c.pairs.iter().map(|&(_, j)| blobs[j].centre).collect();
    let detect_us = time(n, || detect(&img, &config.detector).len());
    let roi_us = time(n, || detect_in(&img, &windows, &config.detector).len());
    let match_us = time(n, || {
        correspond(&camera, &target, &blobs, None, &config).is_ok()
    });
    let track_us = time(n, || {
        correspond(&camera, &target, &blobs, Some(&c.solution.pose), &config).is_ok()
    });
    let pnp_us = time(n, || solve_pnp(&camera, &world, &px).is_ok());
    let normalised: Vec<Vector2<f64>> = px.iter().filter_map(|p| camera.undistort(p)).collect();
    let epnp_us = time(n, || epnp(&world, &normalised).is_ok());
    let epnp_n1_us = time(n, || epnp_n1(&world, &normalised).is_some());
    let start = epnp(&world, &normalised)?;
    let refine_us = time(n, || refine(&camera, &world, &px, start).is_ok());
    let locate_us = time(n, || {
        locate(&camera, &target, &img, None, &config).blobs.len()
    });
    // The vision node on a tracked frame: frame in (ROI detection, tracking, PnP), then the
    // platform reading after it, pose out.
    let mut core = agvloc_fusion::vision_node::VisionCore::new(
        camera,
        target.clone(),
        Calibration::default(),
        config.clone(),
        0.01f64.to_radians(),
    );
    let frame_ns = |k: u64| 40_000_000 * k;
    core.platform(0, 0.0);
    core.frame(frame_ns(0) + 20_000_000, &img);
    core.platform(frame_ns(1), 0.0);
    let mut k = 1u64;
    let node_us = time(n, || {
        let mut out = core.frame(frame_ns(k) + 20_000_000, &img);
        k += 1;
        out.extend(core.platform(frame_ns(k), 0.0));
        out.iter().filter(|o| o.fix.is_ok()).count()
    });
    let v = json!({
        "frame": {"width": w, "height": h, "blobs": blobs.len(), "matched": c.pairs.len(), "method": c.method.name()},
        "iterations": n,
        "detect_us": stats(detect_us),
        "roi_detect_us": stats(roi_us),
        "match_us": stats(match_us),
        "track_match_us": stats(track_us),
        "pnp_us": stats(pnp_us),
        "epnp_us": stats(epnp_us),
        "epnp_n1_us": stats(epnp_n1_us),
        "refine_us": stats(refine_us),
        "locate_us": stats(locate_us),
        "node_tracked_frame_us": stats(node_us),
    });
    if a.json {
        print_json(&v)
    } else {
        outln!(
            "{w}×{h}, {} blobs, {} matched ({}); µs median (min–max) over {n}:",
            blobs.len(),
            c.pairs.len(),
            c.method.name()
        );
        for k in [
            "detect_us",
            "roi_detect_us",
            "match_us",
            "track_match_us",
            "pnp_us",
            "epnp_us",
            "epnp_n1_us",
            "refine_us",
            "locate_us",
            "node_tracked_frame_us",
        ] {
            outln!(
                "  {k:<22} {:>9.1}  ({:.1}–{:.1})",
                v[k]["median"].as_f64().unwrap_or(0.0),
                v[k]["min"].as_f64().unwrap_or(0.0),
                v[k]["max"].as_f64().unwrap_or(0.0)
            );
        }
        Ok(())
    }
}
