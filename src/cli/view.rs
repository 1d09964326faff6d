//! `agvloc view` (the bus live in Foxglove) and `agvloc export --foxglove` (a recording for
//! Foxglove): thin adapters to `agvloc-view` (docs/live-view.md).

use super::args::{frame_rate_hz, positive_f64};
use super::{domain_given, print_json, Global};
use agvloc_bus::clock::{Clock, MonotonicClock};
use agvloc_bus::topic::Chain;
use agvloc_bus::Bus;
use agvloc_runtime::config::{self, NodeSpec};
use agvloc_view::image::ImageOptions;
use agvloc_view::live::{unix_offset_ns, LiveView, ServerOptions};
use agvloc_view::{ChainView, SceneConfig};
use anyhow::{bail, Context as _};
use serde_json::json;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// What the scene is drawn with, and how much of it is sent.
#[derive(Debug, clap::Args)]
pub struct SceneArgs {
    /// agvloc.toml: the camera, target and calibrations to draw with (its `[vision]` and
    /// `[fusion]` files; with `[back.vision]` and `[fusion.back]` the back camera's too) and,
    /// for `view`, its bus domain. Default: the embedded camera and target of `agvloc sim`, the
    /// rotation centre 2830 mm ahead of the control centre, no back camera.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The most fused poses sent per second (default: `view` 20, `export` every pose).
    #[arg(long, value_parser = positive_f64)]
    pose_hz: Option<f64>,
    /// Camera images sent per second (0: none).
    #[arg(long, default_value_t = 2.0, value_parser = frame_rate_hz)]
    image_hz: f64,
    /// Widest image sent, pixels (a frame is shrunk by a whole factor to fit).
    #[arg(long, default_value_t = 640)]
    image_width_px: u32,
    /// JPEG quality of the image, 1–100.
    #[arg(long, default_value_t = 80)]
    jpeg_quality: u8,
    /// Covariance ellipses are drawn this many times 1 σ.
    #[arg(long, default_value_t = 100.0, value_parser = positive_f64)]
    ellipse_scale: f64,
}

impl SceneArgs {
    /// The scene's configuration, and the config file's domain if one was read.
    fn scene(&self, default_pose_hz: f64) -> anyhow::Result<(SceneConfig, Option<String>)> {
        let mut c = SceneConfig {
            pose_hz: self.pose_hz.unwrap_or(default_pose_hz),
            image_hz: self.image_hz,
            image: ImageOptions {
                max_width_px: self.image_width_px,
                jpeg_quality: self.jpeg_quality,
            },
            ellipse_scale: self.ellipse_scale,
            ..SceneConfig::default()
        };
        let mut domain = None;
        if let Some(path) = &self.config {
            let plan = config::load(path)?;
            // Each chain's camera and calibration from its vision, its rotation centre from
            // the fusion (the back chain drawn where the config has both).
            let mut back_vision = None;
            let mut back_centre = None;
            for (_, spec) in &plan.nodes {
                match spec {
                    NodeSpec::Vision(v) if v.chain == Chain::Back => back_vision = Some(v),
                    NodeSpec::Vision(v) => {
                        c.camera = v.camera;
                        c.targets = v.targets.clone();
                        c.calibration = v.calibration;
                    }
                    NodeSpec::Fusion(f, _) => {
                        let b = f.mounting.rotation_centre_body_m;
                        c.rotation_centre_body_m = [b[0], b[1]];
                        back_centre = f.back.as_ref().map(|k| {
                            let b = k.mounting.rotation_centre_body_m;
                            [b[0], b[1]]
                        });
                    }
                    _ => {}
                }
            }
            c.back = back_vision
                .zip(back_centre)
                .map(|(v, rotation_centre_body_m)| ChainView {
                    camera: v.camera,
                    calibration: v.calibration,
                    rotation_centre_body_m,
                });
            domain = Some(plan.domain);
        }
        c.check().map_err(|e| anyhow::anyhow!(e))?;
        Ok((c, domain))
    }
}

/// Options of `agvloc view`.
#[derive(Debug, clap::Args)]
pub struct ViewArgs {
    /// Address and port of the Foxglove WebSocket server (port 0: any free one).
    #[arg(long, default_value = "127.0.0.1:8765")]
    bind: String,
    #[command(flatten)]
    scene: SceneArgs,
    /// Stop after this long (default: until Ctrl-C).
    #[arg(long, value_parser = positive_f64)]
    duration_s: Option<f64>,
    /// Print a JSON line when listening and one object with what was sent at the end.
    #[arg(long)]
    json: bool,
}

fn bind(s: &str) -> anyhow::Result<(String, u16)> {
    let (host, port) = s
        .rsplit_once(':')
        .with_context(|| format!("--bind wants HOST:PORT, not `{s}`"))?;
    let port: u16 = port
        .parse()
        .with_context(|| format!("--bind: `{port}` is not a port (0–65535)"))?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.parse::<std::net::IpAddr>().is_err() {
        bail!("--bind: `{host}` is not an IP address");
    }
    Ok((host.to_owned(), port))
}

/// Runs `agvloc view`.
pub fn view(global: &Global, a: ViewArgs) -> anyhow::Result<()> {
    let (host, port) = bind(&a.bind)?;
    let (scene, config_domain) = a.scene.scene(20.0)?;
    let domain = match config_domain {
        Some(d) if !domain_given() => d,
        _ => global.domain.clone(),
    };
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock);
    let bus = Bus::open(&domain, "view", clock.clone())?;
    let options = ServerOptions {
        host: host.clone(),
        port,
        ..ServerOptions::default()
    };
    let mut live = LiveView::start(&bus, scene, &options, unix_offset_ns(clock.now_ns()))?;
    let shown = if host.contains(':') {
        format!("[{host}]")
    } else {
        host.clone()
    };
    let url = format!("ws://{shown}:{}", live.port());
    let ready = if a.json {
        print_json(&json!({
            "listening": url, "port": live.port(), "domain": domain, "images": live.has_images(),
        }))
    } else {
        eprintln!("Foxglove: open a connection to {url} (domain `{domain}`); Ctrl-C stops");
        Ok(())
    };
    let start = clock.now_ns();
    let end = a.duration_s.map(|s| start.saturating_add((s * 1e9) as u64));
    let mut clients_max = 0;
    let mut result = ready;
    while result.is_ok() && !super::stop_requested() && end.is_none_or(|e| clock.now_ns() < e) {
        if let Err(e) = live.poll(clock.now_ns()) {
            result = Err(e.into());
            break;
        }
        clients_max = clients_max.max(live.clients());
        bus.wait(Duration::from_millis(5));
    }
    let stats = live.stats();
    let stopped = live.stop(Duration::from_secs(2));
    if !stopped {
        tracing::warn!("a client held the server's shutdown for 2 s; left to end with the process");
    }
    result?;
    if a.json {
        print_json(&json!({
            "domain": domain,
            "duration_s": (clock.now_ns() - start) as f64 / 1e9,
            "clients_max": clients_max,
            "stopped_cleanly": stopped,
            "cpu_s": cpu_s(),
            "sent": stats,
        }))?;
    }
    Ok(())
}

/// CPU time this process's running threads have used, s (/proc/self/task/*/schedstat; a
/// thread that ended meanwhile is left out; `null` where there is no /proc).
fn cpu_s() -> Option<f64> {
    let ns: u64 = std::fs::read_dir("/proc/self/task")
        .ok()?
        .flatten()
        .filter_map(|t| std::fs::read_to_string(t.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<u64>().ok())
        .sum();
    Some(ns as f64 / 1e9)
}

/// Options of `agvloc export`.
#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// Convert to Foxglove's well-known schemas (the one export there is; the native
    /// recording is left as it is).
    #[arg(long, required = true)]
    foxglove: bool,
    /// The recording (agvloc record, the black box, agvloc sim --record).
    input: PathBuf,
    /// The Foxglove MCAP file to write (written whole, then renamed into place).
    output: PathBuf,
    #[command(flatten)]
    scene: SceneArgs,
    /// Print one JSON object with what was read and written.
    #[arg(long)]
    json: bool,
}

/// Runs `agvloc export`.
pub fn export(a: ExportArgs) -> anyhow::Result<()> {
    // A file is not bandwidth-bound: every pose (the fusion's rate is at most 1 kHz).
    let (scene, _) = a.scene.scene(1000.0)?;
    let size = std::fs::metadata(&a.input)
        .with_context(|| format!("cannot read {}", a.input.display()))?
        .len();
    let bar = super::bytes_bar(size, a.json);
    let summary = agvloc_view::export::export(&a.input, &a.output, scene, |b| bar.set_position(b))
        .with_context(|| format!("cannot export {}", a.input.display()))?;
    bar.finish_and_clear();
    if a.json {
        return print_json(&serde_json::to_value(&summary)?);
    }
    outln!(
        "{} → {}: {} messages over {:.1} s ({}), {} images, {} bytes",
        summary.input,
        summary.output,
        summary.messages_read,
        summary.span_s,
        summary.input_end,
        summary.scene.images,
        summary.output_bytes
    );
    if summary.input_damage.any() {
        outln!(
            "the recording is damaged; skipped: {:?}",
            summary.input_damage
        );
    }
    if !summary.scene.not_shown.is_empty() {
        outln!(
            "not shown (raw device traffic): {:?}",
            summary.scene.not_shown
        );
    }
    Ok(())
}

/// Options of `agvloc bench view`.
#[derive(Debug, clap::Args)]
pub struct ViewBenchArgs {
    /// A frame to time (default: one rendered from --view).
    #[arg(long)]
    image: Option<PathBuf>,
    #[command(flatten)]
    setup: super::vision::Setup,
    #[command(flatten)]
    view: super::vision::ViewArgs,
    /// Repetitions of each stage.
    #[arg(long, default_value_t = 50)]
    iterations: u32,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Runs `agvloc bench view`: what the view spends on one camera frame (the whole frame and the
/// 1280 × 1024 window around the target: blob detection, LED match, shrink, JPEG, annotations)
/// and on one fused pose (its pose, transform, ellipse and stats, encoded into an MCAP sink).
pub fn bench_view(a: ViewBenchArgs) -> anyhow::Result<()> {
    use super::vision::{stats, time};
    use agvloc_bus::payload::{
        FrameHeader, FusionPose, MsgHeader, PIXEL_FORMAT_MONO8, STATE_TRACKING,
    };
    let (camera, target) = a.setup.load()?;
    let targets = agvloc_fusion::target::TargetSet::single(target.clone());
    let (w, h, pixels) = match &a.image {
        Some(p) => match super::vision::read_frame(p, &camera)? {
            super::vision::Frame::Mono8(w, h, d) => (w, h, d),
            super::vision::Frame::Mono16(..) => bail!("bench view times Mono8 frames"),
        },
        #[cfg(feature = "sim")]
        None => {
            let pose = a.view.pose(&target)?;
            let f = agvloc_mocks::render::render(
                &camera,
                &target,
                &pose,
                &agvloc_mocks::render::RenderConfig::default(),
            );
            (f.width, f.height, f.pixels)
        }
        #[cfg(not(feature = "sim"))]
        None => {
            let _ = &a.view;
            bail!("this build has no renderer (feature `sim`): give --image FRAME.png")
        }
    };
    let n = a.iterations.max(1);
    let options = ImageOptions::default();
    let header = |w: usize, h: usize, ox: usize, oy: usize| FrameHeader {
        width: w as u32,
        height: h as u32,
        pixel_format: PIXEL_FORMAT_MONO8,
        offset_x_px: ox as u32,
        offset_y_px: oy as u32,
        ..FrameHeader::default()
    };
    let full = header(w, h, 0, 0);
    let first = agvloc_view::image::annotate(&full, &pixels, &camera, &targets, &options)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let full_us = time(n, || {
        agvloc_view::image::annotate(&full, &pixels, &camera, &targets, &options)
            .map(|a| a.jpeg.len())
    });
    // The camera node's window: 1280 × 1024 centred on the frame (where the servo keeps the
    // target), or the whole frame if it is smaller.
    let (ww, wh) = (1280.min(w), 1024.min(h));
    let (ox, oy) = ((w - ww) / 2, (h - wh) / 2);
    let window: Vec<u8> = (0..wh)
        .flat_map(|y| {
            pixels[(oy + y) * w + ox..(oy + y) * w + ox + ww]
                .iter()
                .copied()
        })
        .collect();
    let win = header(ww, wh, ox, oy);
    let windowed = agvloc_view::image::annotate(&win, &window, &camera, &targets, &options)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let window_us = time(n, || {
        agvloc_view::image::annotate(&win, &window, &camera, &targets, &options)
            .map(|a| a.jpeg.len())
    });
    // One pose into a Foxglove context with an MCAP sink in memory (what a client's encoding
    // costs), every pose sent.
    let ctx = agvloc_view::foxglove::Context::new();
    let sink = ctx
        .mcap_writer()
        .create(std::io::Cursor::new(Vec::new()))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut scene = agvloc_view::Scene::new(
        &ctx,
        SceneConfig {
            pose_hz: 1000.0,
            ..SceneConfig::default()
        },
        0,
    )?;
    let mut k = 0u64;
    let pose_us = time(n.saturating_mul(20), || {
        k += 1;
        let t = k * 16_666_667;
        let h = MsgHeader {
            seq: k,
            t_event_ns: t,
            t_publish_ns: t + 2_000_000,
        };
        let p = FusionPose {
            x_m: 7.0 + k as f64 * 1e-3,
            y_m: 0.5,
            yaw_rad: 0.1,
            covariance: [4e-6, 1e-7, 0.0, 1e-7, 2e-6, 0.0, 0.0, 0.0, 1e-8],
            state: STATE_TRACKING,
            leds_used: 16,
            ..FusionPose::default()
        };
        scene.fusion(&h, &p, t + 2_000_000);
    });
    drop(sink);
    let v = json!({
        "frame": {"width": w, "height": h, "blobs": first.blobs, "matched": first.matched},
        "iterations": n,
        "full_frame": {"annotate_us": stats(full_us), "image_px": [first.width, first.height], "jpeg_bytes": first.jpeg.len()},
        "window": {"annotate_us": stats(window_us), "size_px": [ww, wh], "image_px": [windowed.width, windowed.height], "jpeg_bytes": windowed.jpeg.len(), "matched": windowed.matched},
        "fusion_pose_us": stats(pose_us),
    });
    if a.json {
        return print_json(&v);
    }
    let med = |v: &serde_json::Value| v["median"].as_f64().unwrap_or(f64::NAN);
    outln!(
        "full {}x{}: {:.1} ms per frame ({} B JPEG, {} of {} blobs matched)",
        w,
        h,
        med(&v["full_frame"]["annotate_us"]) / 1e3,
        first.jpeg.len(),
        first.matched,
        first.blobs
    );
    outln!(
        "window {ww}x{wh}: {:.1} ms per frame ({} B JPEG)",
        med(&v["window"]["annotate_us"]) / 1e3,
        windowed.jpeg.len()
    );
    outln!("one fused pose: {:.1} µs", med(&v["fusion_pose_us"]));
    Ok(())
}
