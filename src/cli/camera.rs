//! `agvloc camera list | info | grab | stream`: the camera driver (`docs/camera.md`). The logic
//! is in `agvloc_camera` (backends, the node); this parses options and prints.

use super::{live_bus, print_json, stop_requested, Global};
use agvloc_bus::clock::{Clock, MonotonicClock};
use agvloc_camera::exposure::ExposureConfig;
use agvloc_camera::node::{Latch, NodeConfig};
use agvloc_camera::{Camera, DeviceSpec, FileOptions, Grab, NoLoans, Roi, Settings, Trigger};
use agvloc_runtime::nodes::camera::{CameraBusNode, Opener};
use agvloc_runtime::{HealthReporter, Node, Step};
use anyhow::{bail, Context};
use serde_json::json;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// The camera.
#[derive(Debug, clap::Subcommand)]
pub enum CameraCommand {
    /// List the cameras this build's backends find (GigE Vision discovery, USB3 Vision, V4L2).
    List {
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Model, serial, firmware, link and the GenICam features of one camera.
    Info {
        #[command(flatten)]
        device: DeviceArgs,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Grab frames: count complete, incomplete and dropped ones; optionally save them as PNGs
    /// with a times.csv, a folder `--device` plays back.
    Grab(GrabArgs),
    /// Stream frames: live rate, blobs and peak; with --publish, onto `camera/frame` (zero copy
    /// where the camera allows), with exposure control and the sensor window on request.
    Stream(StreamArgs),
}

/// Which camera, and what to set on it.
#[derive(Debug, Clone, clap::Args)]
pub struct DeviceArgs {
    /// The camera: a GenICam id, IP address or serial (`aravis:ID`), a V4L2 node
    /// (`/dev/video0`), a folder of PNG/TIFF images, or a recording (`FILE.mcap`).
    #[arg(long)]
    device: String,
    /// Pixel format: Mono8, Mono10, Mono12 or Mono16.
    #[arg(long)]
    pixel_format: Option<String>,
    /// Exposure time, µs.
    #[arg(long, value_parser = super::args::positive_f64)]
    exposure_us: Option<f64>,
    /// Analogue gain, dB.
    #[arg(long, value_parser = super::args::finite_f64)]
    gain_db: Option<f64>,
    /// Frame rate, Hz (free running).
    #[arg(long, value_parser = super::args::positive_f64)]
    frame_rate_hz: Option<f64>,
    /// Trigger: free-run, line1 or software.
    #[arg(long, value_parser = parse_trigger)]
    trigger: Option<Trigger>,
    /// Sensor window X,Y,WIDTH,HEIGHT, pixels.
    #[arg(long, value_parser = Roi::parse)]
    window: Option<Roi>,
    /// GigE Vision packet size, bytes (default: negotiated with the camera).
    #[arg(long)]
    packet_size: Option<u32>,
    /// GigE Vision receive socket buffer, bytes (default: the frame's size).
    #[arg(long)]
    socket_buffer_bytes: Option<u32>,
    /// Image folders without a times.csv: their frame rate, Hz.
    #[arg(long, value_parser = super::args::positive_f64)]
    rate_hz: Option<f64>,
    /// Folders and recordings: start again at the end.
    #[arg(long = "loop")]
    looped: bool,
    /// Folders and recordings: as fast as frames are taken, not at their times.
    #[arg(long)]
    fast: bool,
}

fn stall_seconds(s: &str) -> Result<f64, String> {
    super::args::positive_at_most(s, 86_400.0)
}

fn parse_latch(s: &str) -> Result<Latch, String> {
    s.parse()
}

fn parse_trigger(s: &str) -> Result<Trigger, String> {
    s.parse()
}

impl DeviceArgs {
    fn spec(&self) -> anyhow::Result<DeviceSpec> {
        DeviceSpec::parse(&self.device).map_err(anyhow::Error::msg)
    }

    fn settings(&self) -> anyhow::Result<Settings> {
        let pixel_format = match &self.pixel_format {
            Some(n) => Some(agvloc_camera::pixel_format_code(n).ok_or_else(|| {
                anyhow::anyhow!("--pixel-format `{n}`: Mono8, Mono10, Mono12 or Mono16")
            })?),
            None => None,
        };
        let s = Settings {
            pixel_format,
            roi: self.window,
            exposure_us: self.exposure_us,
            gain_db: self.gain_db,
            frame_rate_hz: self.frame_rate_hz,
            trigger: self.trigger,
            packet_size: self.packet_size,
            socket_buffer_bytes: self.socket_buffer_bytes,
        };
        s.validate().map_err(anyhow::Error::msg)?;
        Ok(s)
    }

    fn files(&self) -> FileOptions {
        FileOptions {
            rate_hz: self.rate_hz,
            looped: self.looped,
            as_fast_as_possible: self.fast,
            frames_topic: None,
        }
    }

    fn open(&self) -> anyhow::Result<Box<dyn Camera>> {
        self.open_of(agvloc_bus::topic::Chain::Front)
    }

    /// The camera of chain `chain`: a recording plays that chain's frames.
    fn open_of(&self, chain: agvloc_bus::topic::Chain) -> anyhow::Result<Box<dyn Camera>> {
        use agvloc_bus::topic::{CameraFrameTopic, SliceTopic};
        let clock: Arc<dyn Clock> = Arc::new(MonotonicClock);
        let files = FileOptions {
            frames_topic: Some(chain.topic(CameraFrameTopic::NAME)),
            ..self.files()
        };
        Ok(agvloc_camera::open(&self.spec()?, &files, clock)?)
    }
}

/// Options of `camera grab`.
#[derive(Debug, clap::Args)]
pub struct GrabArgs {
    #[command(flatten)]
    device: DeviceArgs,
    /// Complete frames to grab.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    count: u64,
    /// Save them here as frame-NNNNNN.png with times.csv (created if missing).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 30.0, value_parser = super::args::positive_f64)]
    timeout_s: f64,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Options of `camera stream`.
#[derive(Debug, clap::Args)]
pub struct StreamArgs {
    #[command(flatten)]
    device: DeviceArgs,
    /// Publish the frames on `camera/frame` (`back/camera/frame` with --chain back).
    #[arg(long)]
    publish: bool,
    /// With --publish, the camera chain it serves: front (camera/frame, platform/state, camera 0) or back
    /// (back/camera/frame, back/platform/state, camera 1).
    #[arg(long, value_enum, default_value_t = super::args::ChainArg::Front)]
    chain: super::args::ChainArg,

    /// Keep the brightest LED's peak in a band below saturation (needs the vision node's
    /// `vision/blobs`).
    #[arg(long)]
    exposure_control: bool,
    /// The controller's shortest and longest exposure, µs: MIN,MAX.
    #[arg(long, default_value = "20,20000")]
    exposure_limits_us: String,
    /// Read a WIDTHxHEIGHT sensor window around the target the vision tracks (the full
    /// sensor while it is lost).
    #[arg(long)]
    follow_window: Option<String>,
    /// From the end of the exposure to the first packet, µs (the camera's readout delay).
    #[arg(long, default_value_t = 0.0, value_parser = super::args::non_negative_f64)]
    latency_us: f64,
    /// Where the camera latches its frame timestamp: start (of the exposure; GenICam frame
    /// start, most cameras) or end (Aravis's fake cameras).
    #[arg(long, default_value = "start", value_parser = parse_latch)]
    timestamp_latch: Latch,
    /// The largest frame the bus takes, MiB (2560×2048 Mono16 is 10 MiB).
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=512))]
    max_frame_mib: u64,
    /// No frame for this long: the camera is reopened, seconds (at most a day).
    #[arg(long, default_value_t = 2.0, value_parser = stall_seconds)]
    stall_s: f64,
    /// Stop after this many published frames.
    #[arg(long)]
    count: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long, value_parser = super::args::positive_f64)]
    duration_s: Option<f64>,
    /// At the end, print the counters as one JSON object.
    #[arg(long)]
    json: bool,
}

/// Runs a `camera` subcommand.
pub fn run(global: &Global, cmd: CameraCommand) -> anyhow::Result<()> {
    match cmd {
        CameraCommand::List { json } => list(json),
        CameraCommand::Info { device, json } => info(&device, json),
        CameraCommand::Grab(a) => grab(a),
        CameraCommand::Stream(a) => stream(global, a),
    }
}

fn list(json: bool) -> anyhow::Result<()> {
    let cams = agvloc_camera::list()?;
    if json {
        return print_json(&json!({"cameras": cams, "backends": agvloc_camera::backends()}));
    }
    if cams.is_empty() {
        outln!(
            "no camera found (backends in this build: {})",
            agvloc_camera::backends().join(", ")
        );
    }
    for c in cams {
        outln!(
            "{}  {} {}  {}  {}",
            c.id,
            c.vendor,
            c.model,
            c.protocol,
            c.address
        );
    }
    Ok(())
}

fn info(d: &DeviceArgs, json: bool) -> anyhow::Result<()> {
    let settings = d.settings()?;
    let mut cam = d.open()?;
    let applied = cam.configure(&settings)?;
    let features = cam.features();
    let info = cam.info();
    if json {
        let f: serde_json::Map<String, serde_json::Value> = features
            .into_iter()
            .map(|(k, v)| (k, serde_json::Value::String(v)))
            .collect();
        return print_json(&json!({"device": info, "current": applied, "features": f}));
    }
    outln!(
        "{} ({}): {} {}",
        info.id,
        info.protocol,
        info.vendor,
        info.model
    );
    outln!(
        "  serial {}  firmware {}  address {}",
        info.serial,
        info.firmware,
        info.address
    );
    outln!(
        "  {} {}×{} at ({}, {}) of {}×{}, exposure {} µs, gain {} dB, {:.2} Hz",
        applied.pixel_format_name,
        applied.roi.width,
        applied.roi.height,
        applied.roi.x,
        applied.roi.y,
        applied.sensor_width,
        applied.sensor_height,
        applied.exposure_us,
        applied.gain_db,
        applied.frame_rate_hz
    );
    for w in &applied.warnings {
        outln!("  warning: {w}");
    }
    for (k, v) in features {
        outln!("  {k} = {v}");
    }
    Ok(())
}

fn grab(a: GrabArgs) -> anyhow::Result<()> {
    if let Some(dir) = &a.out {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let settings = a.device.settings()?;
    let mut cam = a.device.open()?;
    let applied = cam.configure(&settings)?;
    for w in &applied.warnings {
        tracing::warn!("camera: {w}");
    }
    cam.start(&mut NoLoans)?;
    let clock = MonotonicClock;
    let start = clock.now_ns();
    let deadline = start + (a.timeout_s * 1e9) as u64;
    let (mut frames, mut incomplete, mut timeouts) = (0u64, 0u64, 0u64);
    let mut first_last: Option<(u64, u64)> = None;
    let mut last_id: Option<u64> = None;
    let mut gaps = 0u64;
    let mut times = String::from("file,t_us,exposure_us\n");
    let mut shape = (0, 0, 0u32, 0.0f64);
    let progress = (!a.json && a.count >= 50).then(|| {
        let p = indicatif::ProgressBar::new(a.count);
        p.set_style(
            indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames {elapsed}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        p
    });
    let mut ended = false;
    while frames < a.count && clock.now_ns() < deadline && !stop_requested() {
        match cam.next(Duration::from_millis(200), &mut NoLoans)? {
            Grab::Frame(m, p) => {
                frames += 1;
                if let Some(l) = last_id {
                    let gap = m.frame_id.saturating_sub(l).saturating_sub(1);
                    if gap < 10_000 {
                        gaps += gap;
                    }
                }
                last_id = Some(m.frame_id);
                let t = m.device_ns.unwrap_or(m.host_rx_ns);
                first_last = Some((first_last.map_or(t, |f| f.0), t));
                shape = (m.roi.width, m.roi.height, m.pixel_format, m.exposure_us);
                if let Some(dir) = &a.out {
                    let name = format!("frame-{frames:06}.png");
                    // Mono10/12 are written at full 16-bit scale, as they are published.
                    let (format, pixels) =
                        agvloc_camera::published_pixels(m.pixel_format, p.bytes());
                    agvloc_camera::sequence::write_png(
                        &dir.join(&name),
                        m.roi.width,
                        m.roi.height,
                        format,
                        &pixels,
                    )?;
                    let t_us = t.saturating_sub(first_last.map_or(t, |f| f.0)) as f64 / 1e3;
                    // The exposure when the camera says it (a file source may not know it).
                    let exposure = if m.exposure_us.is_finite() && m.exposure_us > 0.0 {
                        format!("{}", m.exposure_us)
                    } else {
                        String::new()
                    };
                    times.push_str(&format!("{name},{t_us:.3},{exposure}\n"));
                }
                if let Some(p) = &progress {
                    p.set_position(frames);
                }
            }
            Grab::Incomplete { .. } => incomplete += 1,
            Grab::Timeout => timeouts += 1,
            Grab::End => {
                ended = true;
                break;
            }
        }
    }
    let dropped = gaps + cam.dropped();
    cam.stop();
    if let Some(p) = progress {
        p.finish_and_clear();
    }
    if let Some(dir) = &a.out {
        agvloc_camera::sequence::write_atomic(&dir.join("times.csv"), &times)?;
        // What was written is a folder the image-sequence backend plays: checked, not hoped.
        if frames > 0 {
            agvloc_camera::sequence::ImageSequence::open(
                dir,
                &FileOptions::default(),
                Arc::new(MonotonicClock),
            )
            .context("the grabbed folder does not read back")?;
        }
    }
    let fps = match first_last {
        Some((f, l)) if frames > 1 && l > f => (frames - 1) as f64 / ((l - f) as f64 * 1e-9),
        _ => 0.0,
    };
    let format = agvloc_camera::pixel_format_name(shape.2).unwrap_or("?");
    if a.json {
        print_json(&json!({
            "device": cam.info().id,
            "frames": frames, "incomplete": incomplete, "dropped": dropped,
            "timeouts": timeouts, "ended": ended,
            "width": shape.0, "height": shape.1, "pixel_format": format,
            "fps": fps, "exposure_us": shape.3,
        }))?;
    } else {
        outln!(
            "{frames} frames ({incomplete} incomplete, {dropped} dropped), {}×{} {format}, {fps:.2} fps, exposure {} µs",
            shape.0, shape.1, shape.3
        );
    }
    if frames < a.count && !ended && !stop_requested() {
        bail!(super::Reported(format!(
            "only {frames} of {} frames within {} s",
            a.count, a.timeout_s
        )));
    }
    Ok(())
}

/// Two finite numbers above 0, `A,B` or `AxB`.
fn pair(s: &str, what: &str, form: &str) -> anyhow::Result<(f64, f64)> {
    match super::args::number_pair(s, &[',', 'x', 'X'], what, form)? {
        [a, b] if a.is_finite() && b.is_finite() && a > 0.0 && b > 0.0 => Ok((a, b)),
        _ => bail!("{what} `{s}`: two finite numbers above 0"),
    }
}

fn stream(global: &Global, a: StreamArgs) -> anyhow::Result<()> {
    let settings = a.device.settings()?;
    let exposure = if a.exposure_control {
        let (min_us, max_us) = pair(&a.exposure_limits_us, "--exposure-limits-us", "MIN,MAX")?;
        let cfg = ExposureConfig {
            min_us,
            max_us,
            ..ExposureConfig::default()
        };
        cfg.validate().map_err(anyhow::Error::msg)?;
        Some(cfg)
    } else {
        None
    };
    let window = match &a.follow_window {
        Some(s) => {
            let (w, h) = pair(s, "--follow-window", "WIDTHxHEIGHT")?;
            if w.fract() != 0.0 || h.fract() != 0.0 || w > 65_536.0 || h > 65_536.0 {
                bail!("--follow-window `{s}`: WIDTHxHEIGHT in whole pixels");
            }
            Some((w as u32, h as u32))
        }
        None => None,
    };
    if (exposure.is_some() || window.is_some()) && !a.publish {
        bail!(
            "--exposure-control and --follow-window need --publish (they follow the vision node)"
        );
    }
    let config = NodeConfig {
        latch: a.timestamp_latch,
        settings,
        exposure,
        window,
        latency_us: a.latency_us,
        stall_ms: a.stall_s * 1e3,
        ..NodeConfig::default()
    };
    let device = a.device.clone();
    let chain: agvloc_bus::topic::Chain = a.chain.into();
    let open: Opener = Box::new(move || {
        device
            .open_of(chain)
            .map_err(|e| agvloc_camera::CameraError::Device {
                device: device.device.clone(),
                reason: format!("{e:#}"),
            })
    });
    let clock = MonotonicClock;
    let start = clock.now_ns();
    let bus = if a.publish {
        Some(live_bus(global, chain.node("camera"))?)
    } else {
        None
    };
    let mut node = CameraBusNode::new(
        config,
        open,
        bus.as_ref(),
        (a.max_frame_mib << 20) as usize,
        a.count,
        a.chain.into(),
    )?;
    let mut health = bus
        .as_ref()
        .map(|b| HealthReporter::new(b, chain.node("camera")))
        .transpose()?;
    let mut last_print = start;
    let mut printed = 0u64;
    loop {
        let now = clock.now_ns();
        let timed_out = a
            .duration_s
            .is_some_and(|d| now.saturating_sub(start) as f64 > d * 1e9);
        if stop_requested() || timed_out {
            break;
        }
        let step = node.step(now)?;
        if let Some(h) = health.as_mut() {
            h.tick(now, &node.counters())?;
        }
        match step {
            Step::Ended => break,
            Step::Wait(d) => std::thread::sleep(d),
            Step::Busy | Step::Idle => {}
        }
        let c = node.camera().counters();
        if !a.json && now.saturating_sub(last_print) >= 1_000_000_000 {
            let rate = (c.published - printed) as f64 / ((now - last_print) as f64 * 1e-9);
            printed = c.published;
            last_print = now;
            let cam = node.camera();
            let blobs = node
                .blob_view()
                .map_or("-".to_owned(), |(n, p)| format!("{n} (peak {p:.0})"));
            outln!(
                "{}: {rate:.1} fps, {} frames, {} incomplete, {} dropped, blobs {blobs}, frame peak {}, window {}, exposure {}",
                node.state_text(),
                c.published,
                c.incomplete,
                c.dropped,
                cam.peak_dn().map_or("-".to_owned(), |p| format!("{p:.0}")),
                cam.window().map_or("full".to_owned(), |r| format!("{}×{}+{}+{}", r.width, r.height, r.x, r.y)),
                cam.exposure_us().map_or("as set".to_owned(), |e| format!("{e:.0} µs")),
            );
        }
    }
    node.finish(clock.now_ns())?;
    let cam = node.camera();
    let c = cam.counters();
    if a.json {
        let elapsed = clock.now_ns().saturating_sub(start) as f64 * 1e-9;
        print_json(&json!({
            "counters": c,
            "state": cam.state(),
            "applied": cam.applied(),
            "window": cam.window(),
            "exposure_us": cam.exposure_us(),
            "fps": if elapsed > 0.0 { c.published as f64 / elapsed } else { 0.0 },
            "peak_dn": cam.peak_dn(),
        }))?;
    }
    Ok(())
}
