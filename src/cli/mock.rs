//! `agvloc mock platform|imu|plc`: simulated devices for testing without hardware.

use super::print_json;
use agvloc_fusion::kinematics::{Geometry, Twist};
use agvloc_mocks::faults::FaultPlan;
use agvloc_mocks::imu::{ImuConfig, SimImu};
use agvloc_mocks::platform::{HeadConfig, SimHead};
use agvloc_mocks::plc::{send_tcp, send_udp, SimPlc};
use agvloc_mocks::serial_device::{DeviceThread, SerialDevice};
use agvloc_mocks::world::Trajectory;
use agvloc_plc::geometry;
use agvloc_plc::receiver::Listen;
use serde_json::json;
use std::path::PathBuf;
use std::time::Duration;

/// Simulated devices.
#[derive(Debug, clap::Subcommand)]
pub enum MockCommand {
    /// A simulated PLC sending odometry telegrams to agvloc.
    Plc(PlcArgs),
    /// A simulated Pelco-D pan head on a pseudo-terminal, until Ctrl-C.
    Platform(PlatformArgs),
    /// A simulated Xsens IMU on a pseudo-terminal, until Ctrl-C.
    Imu(ImuArgs),
    /// A GigE Vision camera (Aravis's fake device) showing the rendered LED target, until
    /// Ctrl-C. Run it in a private network namespace (docs/camera.md).
    Camera(CameraArgs),
    /// The whole simulated hall as device traffic in real time: the platform and the IMU on
    /// pseudo-terminals, the PLC over UDP, the camera as a GigE Vision device, all from one
    /// world; writes the agvloc.toml for `agvloc run` and the ground truth
    /// (docs/commissioning.md). Run it in a private network namespace (the camera).
    Hall(HallArgs),
}

/// Options of `agvloc mock hall`.
#[derive(Debug, clap::Args)]
pub struct HallArgs {
    /// The seed: the AGV as built and calibrated, every noise (the same AGV as `agvloc sim
    /// --seed N --vision render`).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// What happens: nominal, target-blocked, imu-unplug, plc-stop, camera-restart,
    /// serial-garbage (the paper's path and target), or long-path, long-path-blocked (sim's
    /// long path past seven targets, handing over; docs/targets.md).
    #[arg(long, default_value = "nominal")]
    scenario: agvloc_mocks::hall::HallScenario,
    /// Camera chains: 1, or 2 (front and back; the long path only).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=2))]
    cameras: u8,
    /// How long to play, s (default: the whole path: 5 s standing then the paper's 55 s, or the
    /// long path's 193 s; at most 4 h: the truth is written ahead).
    #[arg(long, value_parser = super::args::positive_f64)]
    duration_s: Option<f64>,
    /// Where the serial devices appear: DIR/platform and DIR/imu (symlinks to their
    /// pseudo-terminals), and DIR/platform-back for the back camera's head.
    #[arg(long, default_value = "/tmp/agvloc-hall")]
    dir: PathBuf,
    /// Where the PLC sends its telegrams (UDP). Not the production port (30100) by default.
    #[arg(long, default_value = "127.0.0.1:30101")]
    plc_to: std::net::SocketAddr,
    /// The camera's GigE Vision address.
    #[arg(long, default_value = "127.0.0.1")]
    camera_address: String,
    /// The back camera's GigE Vision address (two cameras): another loopback address, which
    /// must be on the loopback interface (`ip addr add 127.0.0.2/8 dev lo` in the private
    /// network namespace, as scripts/hall-run does).
    #[arg(long, default_value = "127.0.0.2")]
    back_camera_address: String,
    /// No camera (the serial devices and the PLC only; no network namespace needed).
    #[arg(long)]
    no_camera: bool,
    /// The camera's frame rate, Hz.
    #[arg(long, default_value_t = 25.0, value_parser = super::args::positive_f64)]
    camera_rate_hz: f64,
    /// Write the agvloc.toml that points `agvloc run` at these devices here (and the files it
    /// names beside it: hall-camera.toml, hall-target.toml or hall-targets.toml,
    /// hall-calibration.toml, hall-agv.toml; with two cameras hall-camera-back.toml and
    /// hall-calibration-back.toml).
    #[arg(long)]
    write_config: Option<PathBuf>,
    /// The gateway address the written config gives `agvloc run`.
    #[arg(long, default_value = "127.0.0.1:1502")]
    gateway_bind: std::net::SocketAddr,
    /// A black-box folder for the written config (none: no black box).
    #[arg(long)]
    blackbox: Option<PathBuf>,
    /// Write the ground truth here: t_ms,x_mm,y_mm,yaw_deg every 10 ms, the control centre,
    /// t_ms on agvloc's clock (as registers 10–11 carry the pose time).
    #[arg(long)]
    truth: Option<PathBuf>,
    /// Send even to the PLC port of a production daemon (see `mock plc`).
    #[arg(long)]
    into_production: bool,
    /// Print JSON: one line when the devices are ready, one at the end.
    #[arg(long)]
    json: bool,
}

/// Options of `agvloc mock camera`.
#[derive(Debug, clap::Args)]
pub struct CameraArgs {
    #[command(flatten)]
    setup: super::vision::Setup,
    /// The address to serve GigE Vision on.
    #[arg(long, default_value = "127.0.0.1")]
    address: String,
    /// Serial number (the device's id becomes Aravis-Fake-SERIAL... as Aravis names it).
    #[arg(long, default_value = "AGVLOC01")]
    serial: String,
    /// A view DISTANCE_M,BEARING_DEG[,ROLL_DEG] of the target; repeat for a sequence.
    #[arg(long, default_value = "5,10")]
    view: Vec<String>,
    /// Frames each view of a sequence is shown for.
    #[arg(long, default_value_t = 25, value_parser = clap::value_parser!(u64).range(1..))]
    frames_per_view: u64,
    /// Frame rate at start, Hz (the client may change AcquisitionFrameRate).
    #[arg(long, default_value_t = 25.0, value_parser = super::args::positive_f64)]
    frame_rate_hz: f64,
    /// The exposure at which the LEDs peak at the renderer's 230 DN, µs (the device starts there).
    #[arg(long, default_value_t = 2000.0, value_parser = super::args::positive_f64)]
    reference_exposure_us: f64,
    /// Fraction of GVSP packets the device drops.
    #[arg(long, default_value_t = 0.0, value_parser = super::args::non_negative_f64)]
    lost_packets: f64,
    /// Noise realisations rendered per view (frames cycle through them).
    #[arg(long, default_value_t = 4)]
    noise_frames: usize,
    /// Vibration jitter of the image, σ px (0: a camera on a tripod).
    #[arg(long, default_value_t = 0.0, value_parser = super::args::non_negative_f64)]
    jitter_px: f64,
    /// Dust attenuation factor (1 clean).
    #[arg(long, default_value_t = 1.0, value_parser = super::args::non_negative_f64)]
    dust: f64,
    /// Seed of the noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The LEDs peak at the renderer's 230 DN at this distance (m) and the reference exposure,
    /// brighter nearer by the square of the distance (default: 230 DN at any distance).
    #[arg(long, value_parser = super::args::positive_f64)]
    bright_at_m: Option<f64>,
    /// Print one JSON object (the device and each view's truth) when it is serving.
    #[arg(long)]
    json: bool,
}

/// What every simulated serial device takes.
#[derive(Debug, clap::Args)]
pub struct SerialMockArgs {
    /// The path to make the device reachable at (a symlink to its pseudo-terminal); default
    /// /tmp/agvloc-mock-DEVICE.
    #[arg(long)]
    link: Option<PathBuf>,
    /// Faults on what the device sends (the same forms as for `mock plc`).
    #[arg(long, default_value = "")]
    faults: String,
    /// Send nothing after this many messages (a frozen device).
    #[arg(long)]
    freeze_after: Option<u64>,
    /// Print one JSON object when the device is ready.
    #[arg(long)]
    json: bool,
}

impl SerialMockArgs {
    fn plan(&self) -> anyhow::Result<FaultPlan> {
        FaultPlan::parse(&self.faults, 1 << 20).map_err(anyhow::Error::msg)
    }

    /// Announces where the device is and keeps it running until Ctrl-C.
    fn serve<D: SerialDevice>(&self, device: D, what: &str) -> anyhow::Result<()> {
        let link = self
            .link
            .clone()
            .unwrap_or_else(|| PathBuf::from(format!("/tmp/agvloc-mock-{what}")));
        let dev = DeviceThread::spawn(device, &link)?;
        if self.json {
            print_json(&json!({"device": what, "port": dev.path()}))?;
        } else {
            outln!(
                "simulated {what} at {} (Ctrl-C stops it)",
                dev.path().display()
            );
        }
        use std::io::Write;
        std::io::stdout().flush()?;
        while !super::stop_requested() {
            std::thread::sleep(Duration::from_millis(20));
        }
        Ok(())
    }
}

/// Options of `agvloc mock platform`.
#[derive(Debug, clap::Args)]
pub struct PlatformArgs {
    #[command(flatten)]
    common: SerialMockArgs,
    /// Pelco-D address.
    #[arg(long, default_value_t = 1)]
    address: u8,
    /// The head does not acknowledge commands.
    #[arg(long)]
    no_ack: bool,
    /// Speed of absolute moves, deg/s.
    #[arg(value_parser = super::args::positive_f64, long, default_value_t = 30.0)]
    goto_speed_dps: f64,
}

/// Options of `agvloc mock imu`.
#[derive(Debug, clap::Args)]
pub struct ImuArgs {
    #[command(flatten)]
    common: SerialMockArgs,
    /// Start measuring without being configured (for `agvloc imu --passive`).
    #[arg(long)]
    measuring: bool,
    /// Output rate until configured otherwise, Hz.
    #[arg(value_parser = super::args::positive_f64, long, default_value_t = 60.0)]
    rate_hz: f64,
    /// Yaw rate the IMU measures, deg/s.
    #[arg(value_parser = super::args::finite_f64, long, default_value_t = 0.0)]
    yaw_rate_dps: f64,
}

/// Options of `agvloc mock plc`.
#[derive(Debug, clap::Args)]
pub struct PlcArgs {
    /// Where agvloc listens: udp://HOST:PORT or tcp://HOST:PORT. The default is not the
    /// production port (30100), so that a mock never feeds a running system by accident.
    #[arg(long, default_value = "udp://127.0.0.1:30101")]
    to: Listen,
    /// Telegrams to send.
    #[arg(long, default_value_t = 100)]
    count: u64,
    /// Telegrams per second (the PLC cycle is 100 ms: 10); 0 = as fast as possible.
    #[arg(value_parser = super::args::non_negative_f64, long, default_value_t = 10.0)]
    rate_hz: f64,
    /// The vehicle's body twist: vx (m/s), vy (m/s), ω (deg/s).
    #[arg(long, default_value = "0.3,0,2", value_parser = parse_twist, conflicts_with = "path")]
    twist: Twist,
    /// Instead of a constant twist, follow a simulated path's ground truth at the PLC cycle:
    /// `fig15` (the paper's kinematic experiment, 55 s).
    #[arg(long)]
    path: Option<String>,
    /// Wheel positions (agv.toml); default a 4.0 m × 1.6 m rectangle.
    #[arg(long)]
    geometry: Option<PathBuf>,
    /// Faults: comma-separated FAULT:PERIOD (every PERIOD-th telegram) or FAULT@INDEX (exactly
    /// that one, from 0); FAULT is drop, duplicate, corrupt, reorder, garbage, truncate, range
    /// or magic (e.g. corrupt:7,drop@12).
    #[arg(long, default_value = "")]
    faults: String,
    /// Send even to the PLC port of a production daemon (`agvloc run` in the production bus
    /// domain) that listens there: without it, the mock refuses.
    #[arg(long)]
    into_production: bool,
    /// Print one JSON object at the end.
    #[arg(long)]
    json: bool,
}

fn parse_twist(s: &str) -> Result<Twist, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|e| format!("{x:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v[..] {
        [vx, vy, w] if v.iter().all(|x| x.is_finite()) => Ok(Twist {
            vx_mps: vx,
            vy_mps: vy,
            omega_radps: w.to_radians(),
        }),
        _ => Err(format!(
            "{s:?}: expected three finite numbers vx,vy,omega_dps"
        )),
    }
}

/// Runs a `mock` subcommand.
pub fn run(global: &super::Global, cmd: MockCommand) -> anyhow::Result<()> {
    match cmd {
        MockCommand::Plc(a) => plc(a),
        MockCommand::Platform(a) => platform(a),
        MockCommand::Imu(a) => imu(a),
        MockCommand::Camera(a) => camera(a),
        MockCommand::Hall(a) => hall(global, a),
    }
}

fn hall(global: &super::Global, a: HallArgs) -> anyhow::Result<()> {
    use agvloc_mocks::hall::{
        ChainSetup, DaemonSetup, HallRun, HallSetup, HallWorld, LONGEST_HALL_S,
    };
    use anyhow::Context as _;
    // The domain the written config gives `agvloc run`: the simulation's, or the one given;
    // never the production one (a simulated hall runs beside it, never in it).
    if super::domain_given() && global.domain == super::PRODUCTION_DOMAIN {
        anyhow::bail!(
            "a simulated hall never runs in the production bus domain `{}` (its config would \
             point a daemon at the simulated devices there); give another --domain \
             (--into-production unlocks only the PLC port)",
            super::PRODUCTION_DOMAIN
        );
    }
    let domain = super::simulation_domain(global, false)?;
    if a.duration_s.is_some_and(|d| d > LONGEST_HALL_S) {
        anyhow::bail!(
            "--duration-s {}: at most {LONGEST_HALL_S} s (the truth is computed ahead)",
            a.duration_s.unwrap_or_default()
        );
    }
    refuse_production_plc(&Listen::Udp(a.plc_to), a.into_production)?;
    if !a.json {
        eprintln!(
            "simulating the hall (seed {}, {}): drawing and calibrating the AGV…",
            a.seed, a.scenario
        );
    }
    if a.cameras == 2 && !a.scenario.is_long_path() {
        anyhow::bail!(
            "--cameras 2 needs --scenario long-path or long-path-blocked (the paper's path has \
             one target, in front of the AGV): not {}",
            a.scenario
        );
    }
    if a.cameras == 2 && !a.no_camera && a.back_camera_address == a.camera_address {
        anyhow::bail!(
            "--back-camera-address {}: the back camera needs an address of its own (two fake \
             GigE Vision devices cannot share one)",
            a.back_camera_address
        );
    }
    let world = HallWorld::new(a.seed, a.scenario, a.duration_s, a.cameras)?;
    std::fs::create_dir_all(&a.dir).with_context(|| format!("cannot make {}", a.dir.display()))?;
    let setup = HallSetup {
        platform_link: a.dir.join("platform"),
        imu_link: a.dir.join("imu"),
        plc_to: a.plc_to,
        camera_address: (!a.no_camera).then(|| a.camera_address.clone()),
        camera_serial: "HALL01".into(),
        camera_rate_hz: a.camera_rate_hz,
        back: (a.cameras == 2).then(|| ChainSetup {
            platform_link: a.dir.join("platform-back"),
            camera_address: (!a.no_camera).then(|| a.back_camera_address.clone()),
            camera_serial: "HALL02".into(),
        }),
    };
    let mut run = HallRun::start(world, setup.clone())?;
    let t0_ns = run.t0_ns();
    if let Some(p) = &a.truth {
        super::calibrate::write_checked(p, &run.world().truth_csv(t0_ns), |_, _| Ok(()))?;
    }
    if let Some(p) = &a.write_config {
        let daemon = DaemonSetup {
            gateway_bind: a.gateway_bind,
            blackbox: a.blackbox.clone(),
            domain,
        };
        write_hall_config(p, &run.world().config_files(&setup, &daemon)?)?;
    }
    let ready = json!({
        "ready": true,
        "seed": a.seed,
        "scenario": a.scenario.name(),
        "t0_ms": t0_ns as f64 * 1e-6,
        "duration_s": run.world().duration_s,
        "cameras": run.world().cameras(),
        "platform": run.platform_path(0),
        "back_platform": run.platform_path(1),
        "imu": run.imu_path(),
        "plc_to": a.plc_to.to_string(),
        "camera": setup.camera_address,
        "back_camera": setup.back.as_ref().and_then(|b| b.camera_address.clone()),
        "targets": run.world().boards.iter().map(|b| b.id).collect::<Vec<_>>(),
        "config": a.write_config,
        "truth": a.truth,
        "events": run.world().events.iter().map(|(t, h)| json!({
            "event": h.name(), "camera": h.camera(), "t_s": t,
            "t_ms": (t0_ns as f64 * 1e-6 + t * 1e3),
        })).collect::<Vec<_>>(),
        // When each telegram is due to leave the PLC, agvloc's clock (for latencies).
        "telegram_t_ms": run.world().wheels().iter()
            .map(|w| t0_ns as f64 * 1e-6 + w.t_s * 1e3).collect::<Vec<_>>(),
    });
    if a.json {
        println!("{ready}");
    } else {
        let back = match (run.platform_path(1), &setup.back) {
            (Some(p), Some(b)) => format!(
                "; back platform {}, back camera {}",
                p.display(),
                b.camera_address.as_deref().unwrap_or("none")
            ),
            _ => String::new(),
        };
        outln!(
            "hall playing for {:.0} s: platform {}, IMU {}, PLC → udp://{}, camera {}{back}; Ctrl-C stops it",
            run.world().duration_s,
            run.platform_path(0).map(|p| p.display().to_string()).unwrap_or_default(),
            run.imu_path().display(),
            a.plc_to,
            setup.camera_address.as_deref().unwrap_or("none"),
        );
    }
    use std::io::Write as _;
    std::io::stdout().flush()?;
    let summary = run.run(&super::stop_requested)?;
    let events: Vec<_> = summary
        .events
        .iter()
        .map(|(t, ns, h)| {
            json!({"event": h.name(), "camera": h.camera(), "t_s": t, "t_ms": *ns as f64 * 1e-6})
        })
        .collect();
    let ms = |t_s: f64| t0_ns as f64 * 1e-6 + t_s * 1e3;
    let turns: Vec<_> = summary
        .turns
        .iter()
        .map(|t| {
            json!({
                "camera": t.camera, "from_s": t.from_s, "to_s": t.to_s,
                "from_ms": ms(t.from_s), "to_ms": ms(t.to_s),
                "from_deg": t.from_deg, "to_deg": t.to_deg,
                "from_target": t.from_target, "to_target": t.to_target,
            })
        })
        .collect();
    let rate = if summary.played_s > 0.0 {
        summary.frames as f64 / summary.played_s
    } else {
        0.0
    };
    if a.json {
        print_json(&json!({
            "played_s": summary.played_s,
            "telegrams": summary.telegrams,
            "frames": summary.frames,
            "back_frames": summary.back_frames,
            "camera_rate_hz": rate,
            "camera_fill_us": summary.fill_us.map(|(min, p50)| json!({"min": min, "p50": p50})),
            "events": events,
            "turns": turns,
        }))
    } else {
        outln!(
            "played {:.1} s: {} telegrams, {} frames ({rate:.1} Hz){}, {} events, {} head turns",
            summary.played_s,
            summary.telegrams,
            summary.frames,
            summary
                .back_frames
                .map(|f| format!(", {f} back frames"))
                .unwrap_or_default(),
            events.len(),
            turns.len()
        );
        Ok(())
    }
}

/// Writes the hall's run file and the files it names, each checked by its reader first and
/// written atomically; the run file last, checked as `agvloc run` reads it.
fn write_hall_config(
    path: &std::path::Path,
    files: &[(String, agvloc_mocks::hall::ConfigFile, String)],
) -> anyhow::Result<()> {
    use agvloc_fusion::files;
    use agvloc_mocks::hall::ConfigFile;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir)?;
    use super::calibrate::write_checked as write;
    for (name, kind, text) in files.iter().filter(|(_, k, _)| *k != ConfigFile::Run) {
        let p = dir.join(name);
        match kind {
            ConfigFile::Camera => write(&p, text, files::parse_camera)?,
            ConfigFile::Target => write(&p, text, files::parse_target)?,
            ConfigFile::Targets => write(&p, text, files::parse_targets)?,
            ConfigFile::Calibration => write(&p, text, files::parse_calibration)?,
            ConfigFile::Geometry | ConfigFile::Run => write(&p, text, |t, n| {
                agvloc_plc::geometry::parse(t, n).map_err(|e| files::FileError::Content {
                    path: n.to_owned(),
                    message: e.to_string(),
                })
            })?,
        }
    }
    let run = files
        .iter()
        .find(|(_, k, _)| *k == ConfigFile::Run)
        .map(|(_, _, t)| t.as_str())
        .unwrap_or_default();
    write(path, run, |t, _| {
        agvloc_runtime::config::plan(t, path)
            .map(|_| ())
            .map_err(|e| files::FileError::Content {
                path: e.path.clone(),
                message: format!("line {}: {}", e.line, e.message),
            })
    })
}

#[cfg(not(feature = "aravis"))]
fn camera(_a: CameraArgs) -> anyhow::Result<()> {
    anyhow::bail!(
        "this agvloc was built without Aravis: the mock GigE Vision camera needs --features aravis (docs/camera.md)"
    )
}

#[cfg(feature = "aravis")]
fn camera(a: CameraArgs) -> anyhow::Result<()> {
    use agvloc_mocks::gv_camera::{MockCameraConfig, MockGvCamera};
    let (cam, target) = a.setup.load()?;
    let views = a
        .view
        .iter()
        .map(|v| super::vision::parse_view(v, &target))
        .collect::<anyhow::Result<Vec<_>>>()?;
    if !(0.0..1.0).contains(&a.lost_packets) {
        anyhow::bail!("--lost-packets {} must be in [0, 1)", a.lost_packets);
    }
    if !(1..=16).contains(&a.noise_frames) {
        anyhow::bail!("--noise-frames {} must be 1 to 16", a.noise_frames);
    }
    let truth: Vec<serde_json::Value> = views
        .iter()
        .map(|p| {
            let c = p.camera_centre();
            json!({"x_m": c[0], "y_m": c[1], "z_m": c[2], "yaw_rad": p.optical_axis_yaw()})
        })
        .collect();
    let mock = MockGvCamera::start(MockCameraConfig {
        address: a.address.clone(),
        serial: a.serial.clone(),
        camera: cam,
        target,
        more_targets: Vec::new(),
        views,
        frames_per_view: a.frames_per_view,
        source: None,
        render: agvloc_mocks::render::RenderConfig {
            seed: a.seed,
            jitter_px: a.jitter_px,
            dust: a.dust,
            ..agvloc_mocks::render::RenderConfig::default()
        },
        reference_exposure_us: a.reference_exposure_us,
        noise_frames: a.noise_frames,
        frame_rate_hz: a.frame_rate_hz,
        lost_packet_ratio: a.lost_packets,
        bright_at_m: a.bright_at_m,
    })?;
    if a.json {
        print_json(&json!({
            "device": "camera", "address": a.address, "serial": a.serial, "views": truth,
        }))?;
    } else {
        outln!(
            "mock GigE Vision camera on {} (serial {}), Ctrl-C to stop",
            a.address,
            a.serial
        );
    }
    while !super::stop_requested() {
        std::thread::sleep(Duration::from_millis(50));
    }
    if !a.json {
        outln!("{} frames served", mock.frames());
    }
    Ok(())
}

fn platform(a: PlatformArgs) -> anyhow::Result<()> {
    let config = HeadConfig {
        address: a.address,
        acks: !a.no_ack,
        goto_speed_dps: a.goto_speed_dps,
        faults: a.common.plan()?,
        freeze_after: a.common.freeze_after,
        ..Default::default()
    };
    a.common.serve(SimHead::new(config), "platform")
}

fn imu(a: ImuArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.rate_hz.is_finite() && a.rate_hz > 0.0,
        "--rate-hz must be positive"
    );
    let config = ImuConfig {
        start_measuring: a.measuring,
        rate_hz: a.rate_hz,
        yaw_rate_radps: a.yaw_rate_dps.to_radians(),
        faults: a.common.plan()?,
        freeze_after: a.common.freeze_after,
        ..Default::default()
    };
    a.common.serve(SimImu::new(config), "imu")
}

/// Refuses to feed the PLC port of a running production daemon (unless `into_production`).
fn refuse_production_plc(to: &Listen, into_production: bool) -> anyhow::Result<()> {
    let Some(daemon) = agvloc_runtime::claim::holder(super::PRODUCTION_DOMAIN) else {
        return Ok(());
    };
    let (Listen::Udp(at) | Listen::Tcp(at)) = to;
    let theirs = daemon
        .plc_listen
        .as_deref()
        .and_then(|l| l.parse::<Listen>().ok());
    let same_port = theirs.is_some_and(|l| {
        let (Listen::Udp(t) | Listen::Tcp(t)) = l;
        t.port() == at.port()
    });
    if same_port && !into_production {
        anyhow::bail!(
            "the production agvloc run (pid {}) listens for the PLC on port {}: a mock would feed \
             the deployed system; give --into-production if that is meant",
            daemon.pid,
            at.port()
        );
    }
    Ok(())
}

/// The default simulated geometry: the wheels of a 5.66 m × 1.835 m AGV, assumed at a
/// 4.0 m wheelbase and a 1.6 m track (the paper gives only the outline).
pub fn default_geometry() -> anyhow::Result<Geometry> {
    Ok(Geometry::rectangle(4.0, 1.6)?)
}

/// How telegrams are sent over one transport ([`send_udp`], [`send_tcp`]).
type SendFn = fn(
    &mut SimPlc,
    std::net::SocketAddr,
    u64,
    &dyn Fn(u64) -> Twist,
    Duration,
    &dyn Fn() -> bool,
) -> std::io::Result<u64>;

fn plc(a: PlcArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.rate_hz.is_finite() && a.rate_hz >= 0.0,
        "--rate-hz must be 0 or positive"
    );
    refuse_production_plc(&a.to, a.into_production)?;
    let geometry = match &a.geometry {
        Some(p) => geometry::load(p)?,
        None => default_geometry()?,
    };
    let faults = FaultPlan::parse(&a.faults, a.count).map_err(anyhow::Error::msg)?;
    let mut sim = SimPlc::new(geometry, faults);
    let period = if a.rate_hz > 0.0 {
        Duration::from_secs_f64(1.0 / a.rate_hz)
    } else {
        Duration::ZERO
    };
    if !a.json {
        eprintln!("simulated PLC sending {} telegrams to {:?}", a.count, a.to);
    }
    let path = match a.path.as_deref() {
        None => None,
        Some("fig15") => Some(Trajectory::paper_fig15()),
        Some(other) => anyhow::bail!("unknown path {other:?}: the paths are fig15"),
    };
    let cycle_s = f64::from(sim.cycle_ms) * 1e-3;
    let twist = |i: u64| match &path {
        Some(p) => p.twist_at(i as f64 * cycle_s),
        None => a.twist,
    };
    let (send, to): (SendFn, _) = match a.to {
        Listen::Udp(to) => (send_udp, to),
        Listen::Tcp(to) => (send_tcp, to),
    };
    let chunks = send(
        &mut sim,
        to,
        a.count,
        &twist,
        period,
        &super::stop_requested,
    )?;
    if a.json {
        print_json(
            &json!({"to": format!("{:?}", a.to), "telegrams": a.count, "chunks_sent": chunks}),
        )
    } else {
        Ok(())
    }
}
