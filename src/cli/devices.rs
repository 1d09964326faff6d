//! `agvloc platform …` and `agvloc imu …`: diagnostics of the serial devices.

use super::{live_bus, print_json, stop_requested, Global};
use agvloc_bus::clock::{Clock, MonotonicClock};
use agvloc_bus::payload::RawHeader;
use agvloc_bus::topic::{RawImuTopic, RawPlatformTopic, SliceTopic};
use agvloc_imu::{ImuSettings, XbusImu};
use agvloc_platform::{AckMode, HeadSettings, PanHead, PelcoHead};
use agvloc_runtime::drive_with;
use agvloc_runtime::nodes::serial::{ImuNode, OpenedLink, PlatformNode, SerialSource, Tracking};
use agvloc_serial::Link;
use serde_json::json;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Where a serial device is.
///
/// Its options are accepted after the device's subcommand as well as before it (`agvloc
/// platform info --port P` and `agvloc platform --port P info`); one of `--port` and `--replay`
/// is required, which is checked when the link is opened.
#[derive(Debug, Clone, clap::Args)]
#[group(skip)]
pub struct PortArgs {
    /// Serial port (a udev symlink such as /dev/agvloc-platform is best).
    #[arg(long, global = true)]
    port: Option<PathBuf>,
    /// Instead of a port, play back what the device sent in a recording (its raw/* channel).
    #[arg(long, global = true)]
    replay: Option<PathBuf>,
    /// Baud rate (8N1).
    #[arg(long, global = true)]
    baud: Option<u32>,
}

impl PortArgs {
    /// The source: the port, or the recording.
    fn source(&self, default_baud: u32) -> anyhow::Result<SerialSource> {
        match (&self.port, &self.replay) {
            (Some(_), Some(_)) => anyhow::bail!("give --port or --replay, not both"),
            (None, Some(rec)) => Ok(SerialSource::Replay(rec.clone())),
            (Some(port), None) => Ok(SerialSource::Port(
                port.clone(),
                self.baud.unwrap_or(default_baud),
            )),
            (None, None) => anyhow::bail!("give --port PORT (or --replay F.mcap)"),
        }
    }

    /// The link: the port, or the recording's `T`; with a bus, every chunk is also
    /// published on `T` (for recording).
    fn open<T: SliceTopic<Header = RawHeader>>(
        &self,
        default_baud: u32,
        tap: Option<&agvloc_bus::Bus<agvloc_bus::ipc::Service>>,
    ) -> anyhow::Result<OpenedLink> {
        self.open_at::<T>(T::NAME, default_baud, tap)
    }

    /// [`Self::open`] with the raw topic under the name `raw` (a camera chain's).
    fn open_at<T: SliceTopic<Header = RawHeader>>(
        &self,
        raw: &'static str,
        default_baud: u32,
        tap: Option<&agvloc_bus::Bus<agvloc_bus::ipc::Service>>,
    ) -> anyhow::Result<OpenedLink> {
        self.source(default_baud)?
            .open_at::<T>(raw, tap, Arc::new(MonotonicClock))
    }
}

/// The rotating platform (Pelco-D).
#[derive(Debug, clap::Args)]
pub struct PlatformArgs {
    #[command(flatten)]
    port: PortArgs,
    /// Pelco-D address of the head.
    #[arg(long, global = true, default_value_t = 1)]
    address: u8,
    /// Lower soft limit, degrees: nothing below it is ever commanded.
    #[arg(value_parser = super::args::angle_deg, long, global = true, default_value_t = 0.0)]
    min_deg: f64,
    /// Upper soft limit, degrees.
    #[arg(value_parser = super::args::angle_deg, long, global = true, default_value_t = 359.99)]
    max_deg: f64,
    /// The head does not acknowledge commands (default: detect it).
    #[arg(long, global = true)]
    no_ack: bool,
    /// How long to wait for each reply, milliseconds.
    #[arg(long, global = true, default_value_t = 100)]
    reply_timeout_ms: u64,
    /// Print one JSON object.
    #[arg(long, global = true)]
    json: bool,
    #[command(subcommand)]
    command: PlatformCommand,
}

/// What to do with the platform.
#[derive(Debug, clap::Subcommand)]
pub enum PlatformCommand {
    /// Read the pan angle.
    Info,
    /// Move to an angle and wait until it is reached.
    Goto {
        /// Target angle, degrees.
        #[arg(value_parser = super::args::angle_deg, allow_negative_numbers = true)]
        deg: f64,
        /// Give up after this many seconds.
        #[arg(value_parser = super::args::positive_f64, long, default_value_t = 30.0)]
        timeout_s: f64,
        /// Reached when within this many degrees.
        #[arg(value_parser = super::args::positive_f64, long, default_value_t = 0.01)]
        tolerance_deg: f64,
    },
    /// Sweep between the soft limits once (the target search), reporting the angle.
    Sweep {
        /// Head speed 1–63.
        #[arg(long, default_value_t = 20)]
        speed: i32,
    },
    /// Poll the angle at 10 Hz; with --publish, publish platform/state and raw/platform (the
    /// platform node); with --track, keep the target centred from vision/blobs.
    Monitor {
        /// Stop after this many readings.
        #[arg(long)]
        count: Option<u64>,
        /// Publish platform/state (and the raw traffic) on the bus.
        #[arg(long)]
        publish: bool,
        /// With --publish, the camera chain it serves: front (camera/frame, platform/state, camera 0) or back
        /// (back/camera/frame, back/platform/state, camera 1).
        #[arg(long, value_enum, default_value_t = super::args::ChainArg::Front)]
        chain: super::args::ChainArg,

        /// Servo tracking: search for the target, then hold it in the image centre, leading the
        /// AGV's rotation from odometry/twist.
        #[arg(long, requires = "publish")]
        track: bool,
        /// Camera focal length for tracking, pixels.
        #[arg(value_parser = super::args::positive_f64, long, default_value_t = 3826.0)]
        fx_px: f64,
        /// Camera principal point column for tracking, pixels.
        #[arg(value_parser = super::args::finite_f64, long, default_value_t = 1280.0)]
        cx_px: f64,
        /// The head's pan speed at Pelco-D speed 0x3F, deg/s (its datasheet): tracking turns
        /// the head at a speed.
        #[arg(long, default_value_t = 30.0, value_parser = super::args::positive_f64)]
        pan_speed_dps: f64,
    },
}

/// The head, the clock of its replies' reception, and whether it is a replay.
type OpenedHead = (PelcoHead<Box<dyn Link>>, Arc<dyn Clock>, bool);

fn head(
    a: &PlatformArgs,
    tap: Option<&agvloc_bus::Bus<agvloc_bus::ipc::Service>>,
    chain: agvloc_bus::topic::Chain,
) -> anyhow::Result<OpenedHead> {
    anyhow::ensure!(
        a.min_deg.is_finite()
            && a.max_deg.is_finite()
            && 0.0 <= a.min_deg
            && a.min_deg < a.max_deg
            && a.max_deg < 360.0,
        "soft limits must satisfy 0 ≤ --min-deg < --max-deg < 360"
    );
    let settings = HeadSettings {
        address: a.address,
        ack: if a.no_ack {
            AckMode::Never
        } else {
            AckMode::Auto
        },
        limits_deg: (a.min_deg, a.max_deg),
        reply_timeout: Duration::from_millis(a.reply_timeout_ms.max(1)),
    };
    let OpenedLink {
        link,
        clock,
        replay,
    } = a
        .port
        .open_at::<RawPlatformTopic>(chain.topic(RawPlatformTopic::NAME), 9600, tap)?;
    Ok((PelcoHead::new(link, settings), clock, replay))
}

/// Runs `agvloc platform …`.
pub fn platform(global: &Global, a: PlatformArgs) -> anyhow::Result<()> {
    let publishing = matches!(a.command, PlatformCommand::Monitor { publish: true, .. });
    let chain: agvloc_bus::topic::Chain = match a.command {
        PlatformCommand::Monitor { chain, .. } => chain.into(),
        _ => agvloc_bus::topic::Chain::Front,
    };
    let bus = if publishing {
        Some(live_bus(global, chain.node("platform"))?)
    } else {
        None
    };
    let (mut h, link_clock, replay) = head(&a, bus.as_ref(), chain)?;
    match a.command {
        PlatformCommand::Info => {
            let pan = h.pan_deg()?;
            if a.json {
                return print_json(&json!({"pan_deg": pan}));
            }
            outln!("pan {pan:.2}°");
        }
        PlatformCommand::Goto {
            deg,
            timeout_s,
            tolerance_deg,
        } => {
            h.goto_deg(deg)?;
            let deadline = Instant::now() + Duration::from_secs_f64(timeout_s.max(0.0));
            let reached = loop {
                let pan = h.pan_deg()?;
                let err = ((pan - deg + 540.0).rem_euclid(360.0) - 180.0).abs();
                if err <= tolerance_deg + 1e-9 {
                    break pan;
                }
                anyhow::ensure!(
                    Instant::now() < deadline && !stop_requested(),
                    "pan {pan:.2}° has not reached {deg:.2}° within {timeout_s} s"
                );
                std::thread::sleep(Duration::from_millis(100));
            };
            if a.json {
                return print_json(&json!({"target_deg": deg, "reached_deg": reached}));
            }
            outln!("reached {reached:.2}° (target {deg:.2}°)");
        }
        PlatformCommand::Sweep { speed } => {
            let (min, max) = h.limits();
            let mut samples = Vec::new();
            let clock = MonotonicClock;
            // Up to the upper limit, then down to the lower one, then stop.
            for (dir, end) in [(1, max), (-1, min)] {
                h.turn(dir * speed.clamp(1, 63))?;
                loop {
                    let pan = h.pan_deg()?;
                    samples.push(json!({"t_ns": clock.now_ns(), "pan_deg": pan}));
                    if !a.json {
                        outln!("{pan:.2}°");
                    }
                    let beyond = if dir > 0 {
                        pan >= end - 1.0
                    } else {
                        pan <= end + 1.0
                    };
                    if beyond || stop_requested() {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
            h.stop()?;
            if a.json {
                return print_json(&json!({"min_deg": min, "max_deg": max, "samples": samples}));
            }
        }
        PlatformCommand::Monitor {
            count,
            publish: _,
            chain: _,
            track,
            fx_px,
            cx_px,
            pan_speed_dps,
        } => {
            let mut readings = Vec::new();
            let mut show = |t_ns: u64, p: f64| -> anyhow::Result<()> {
                if a.json {
                    readings.push(json!({"t_ns": t_ns, "pan_deg": p}));
                } else {
                    outln!("{p:.2}°");
                }
                Ok(())
            };
            // The head's counters and its link's, when the monitoring ends.
            type Tally = (agvloc_platform::PlatformStats, agvloc_serial::LinkStats);
            let tally = |h: &PelcoHead<Box<dyn Link>>| -> Tally { (h.stats(), h.link().stats()) };
            let (s, link) = if let Some(bus) = &bus {
                // The platform node, showing what it publishes.
                anyhow::ensure!(
                    (0.1..=1000.0).contains(&pan_speed_dps),
                    "--pan-speed-dps {pan_speed_dps}: 0.1 to 1000 deg/s"
                );
                let tracking = track.then_some(Tracking {
                    fx_px,
                    cx_px,
                    pan_speed_dps,
                    // Hand-over needs the hall's targets and the fused pose: `agvloc run`.
                    aim: None,
                });
                let mut node =
                    PlatformNode::new(bus, h, link_clock, replay, tracking, count, chain)?;
                drive_with(&mut node, bus, &stop_requested, |n| {
                    if let Some(r) = n.latest() {
                        show(r.t_ns, r.pan_deg)?;
                    }
                    Ok(true)
                })?;
                tally(node.head())
            } else {
                let mut n = 0u64;
                while count.is_none_or(|c| n < c) && !stop_requested() {
                    match h.pan_deg() {
                        Ok(p) => {
                            show(link_clock.now_ns(), p)?;
                            n += 1;
                        }
                        Err(e) => {
                            if replay && !h.link().connected() {
                                break;
                            }
                            tracing::warn!(error = %e, "no pan reading");
                        }
                    }
                    if !replay {
                        std::thread::sleep(Duration::from_millis(100));
                    }
                }
                tally(&h)
            };
            if a.json {
                return print_json(&json!({
                    "readings": readings,
                    "errors": {"timeouts": s.timeouts, "invalid_replies": s.invalid_replies, "checksum": s.checksum_errors, "skipped_bytes": s.skipped_bytes},
                    "link": {"disconnects": link.disconnects, "reconnects": link.reconnects},
                }));
            }
        }
    }
    Ok(())
}

/// The IMU (Xsens XBus).
#[derive(Debug, clap::Args)]
pub struct ImuArgs {
    #[command(flatten)]
    port: PortArgs,
    /// Do not configure: listen to a device that is already measuring.
    #[arg(long, global = true)]
    passive: bool,
    /// Output rate to configure, Hz.
    #[arg(long, global = true, default_value_t = 60)]
    rate_hz: u16,
    /// Print one JSON object.
    #[arg(long, global = true)]
    json: bool,
    #[command(subcommand)]
    command: ImuCommand,
}

/// What to do with the IMU.
#[derive(Debug, clap::Subcommand)]
pub enum ImuCommand {
    /// Configure the device and report its id.
    Info,
    /// Stream samples; with --publish, publish imu/sample and raw/imu (the IMU node).
    Stream {
        /// Stop after this many samples.
        #[arg(long)]
        count: Option<u64>,
        /// Publish imu/sample (and the raw traffic) on the bus.
        #[arg(long)]
        publish: bool,
    },
}

/// Runs `agvloc imu …`.
pub fn imu(global: &Global, a: ImuArgs) -> anyhow::Result<()> {
    let settings = ImuSettings {
        configure: !a.passive,
        rate_hz: a.rate_hz,
        ..Default::default()
    };
    let publishing = matches!(a.command, ImuCommand::Stream { publish: true, .. });
    let bus = if publishing {
        Some(live_bus(global, "imu")?)
    } else {
        None
    };
    let OpenedLink {
        link,
        clock,
        replay,
    } = a.port.open::<RawImuTopic>(115_200, bus.as_ref())?;
    let mut imu = XbusImu::with_clock(link, settings, clock);
    imu.start()?;
    match a.command {
        ImuCommand::Info => {
            let id = imu.device_id().map(|d| format!("{d:08X}"));
            if a.json {
                return print_json(&json!({"device_id": id, "configured": !a.passive}));
            }
            outln!(
                "device id {}",
                id.unwrap_or_else(|| "unknown (passive)".to_owned())
            );
        }
        ImuCommand::Stream { count, publish: _ } => {
            let mut samples = Vec::new();
            let mut n = 0u64;
            let mut show = |batch: &[agvloc_imu::ImuReading]| -> anyhow::Result<u64> {
                for r in batch {
                    let j = json!({
                        "t_ns": r.t_event_ns, "counter": r.counter,
                        "roll_deg": r.euler_deg[0], "pitch_deg": r.euler_deg[1], "yaw_deg": r.euler_deg[2],
                        "rate_z_dps": r.yaw_rate_radps.to_degrees(),
                    });
                    if a.json {
                        samples.push(j);
                    } else {
                        outln!("{j}");
                    }
                }
                Ok(batch.len() as u64)
            };
            let imu = if let Some(bus) = &bus {
                // The IMU node, showing what it publishes.
                let mut node = ImuNode::new(bus, imu, replay, count)?;
                drive_with(&mut node, bus, &stop_requested, |node| {
                    n += show(node.batch())?;
                    Ok(true)
                })?;
                node.into_imu()
            } else {
                let mut batch = Vec::new();
                while count.is_none_or(|c| n < c) && !stop_requested() {
                    batch.clear();
                    imu.poll(Duration::from_millis(100), &mut batch)?;
                    if replay && !imu.link().connected() && batch.is_empty() {
                        break; // the end of the recording
                    }
                    if let Some(c) = count {
                        batch.truncate(usize::try_from(c - n).unwrap_or(usize::MAX));
                    }
                    n += show(&batch)?;
                }
                imu
            };
            let s = imu.stats();
            let errors = json!({
                "checksum": s.checksum, "resync": s.resync, "gaps": s.gaps,
                "duplicates": s.duplicates, "invalid": s.invalid, "reconfigured": s.reconfigured,
                "disconnects": imu.link().stats().disconnects, "reconnects": imu.link().stats().reconnects,
            });
            if a.json {
                return print_json(&json!({"samples": samples, "errors": errors}));
            }
            eprintln!("{n} samples; errors {errors}");
        }
    }
    Ok(())
}
