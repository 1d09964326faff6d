//! `agvloc`: the one binary of the agvloc vision localization system.
//!
//! Every command has `--help`; `--json` prints exactly one JSON object on stdout.
#![forbid(unsafe_code)]

mod cli;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Vision localization for large four-wheel-steering AGVs: an infrared LED target, a camera on
/// a rotating platform, odometry and an IMU, fused into the AGV's pose for its PLC.
#[derive(Debug, Parser)]
#[command(name = "agvloc", version, propagate_version = true)]
struct Cli {
    #[command(flatten)]
    global: cli::Global,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Look at the live bus: list topics, print messages, measure rates.
    #[command(subcommand)]
    Bus(cli::bus::BusCommand),
    /// Every node's state, rates, counters and faults, from their `health` reports.
    Status(cli::status::StatusArgs),
    /// Record bus topics (and the raw device traffic drivers publish) to an MCAP file.
    Record(cli::record::RecordArgs),
    /// Re-publish a recording on the bus, with its original headers and times.
    Replay(cli::record::ReplayArgs),
    /// Summarise a recording: channels, message counts, time span, whether it is complete.
    Inspect(cli::record::InspectArgs),
    /// The live bus in Foxglove: a Foxglove WebSocket server with the pose, the target, the
    /// camera and health (docs/live-view.md).
    View(cli::view::ViewArgs),
    /// Convert a recording to Foxglove's well-known schemas, so that Foxglove opens it.
    Export(cli::view::ExportArgs),
    /// The rotating platform: read the angle, move, sweep, monitor.
    Platform(cli::devices::PlatformArgs),
    /// The IMU: configure, read the device id, stream samples.
    Imu(cli::devices::ImuArgs),
    /// The camera: list, information and GenICam features, grab frames, stream onto the bus.
    #[command(subcommand)]
    Camera(cli::camera::CameraCommand),
    /// The PLC odometry link: receive and check telegrams, publish wheels and twist.
    #[command(subcommand)]
    Plc(cli::plc::PlcCommand),
    /// Simulated devices speaking the real protocols, for testing without hardware.
    #[cfg(feature = "sim")]
    #[command(subcommand)]
    Mock(cli::mock::MockCommand),
    /// The main job: simulate the AGV, its sensors and the hall, run the paper's estimators
    /// and agvloc's on the same data, and print how each did against the truth.
    #[cfg(feature = "sim")]
    Sim(cli::sim::SimArgs),
    /// The field-bus gateway: the pose to the PLC over Modbus TCP (register map v1).
    #[command(subcommand)]
    Gateway(cli::gateway::GatewayCommand),
    /// The whole system from agvloc.toml: every node, supervised (docs/deployment.md).
    Run(cli::run::RunArgs),
    /// The fusion node: odometry, IMU and vision poses from the bus in, `fusion/pose` out.
    Fusion(cli::fusion::FusionArgs),
    /// The vision node: camera frames and platform angles from the bus in, `vision/blobs` and
    /// `vision/pose` out.
    Vision(cli::visionnode::VisionNodeArgs),
    /// Render a frame of the LED target seen from a pose (PNG), with its truth.
    #[cfg(feature = "sim")]
    Render(cli::vision::RenderArgs),
    /// One image → blobs, correspondence with the target's LEDs, camera pose.
    Locate(cli::vision::LocateArgs),
    /// The targets of a hall: whether the vision tells them apart, and LED layouts that it can
    /// (docs/targets.md).
    #[command(subcommand)]
    Targets(cli::targets::TargetsCommand),
    /// The calibrations: target placement, rotation centre, control centre (docs/calibration.md).
    #[command(subcommand)]
    Calibrate(cli::calibrate::CalibrateCommand),
    /// Benchmarks of the hot paths.
    #[command(subcommand)]
    Bench(cli::bench::BenchCommand),
    /// Internal: the receiving process of `agvloc bench bus`.
    #[command(hide = true, name = "__bench-bus-receiver")]
    BenchBusReceiver(cli::bench::ReceiverArgs),
}

impl Command {
    /// Whether the command loops until it is stopped (and checks for the stop request).
    fn runs_until_stopped(&self) -> bool {
        #[cfg(feature = "sim")]
        if matches!(self, Command::Render(_)) || matches!(self, Command::Sim(a) if !a.realtime()) {
            return false;
        }
        !matches!(
            self,
            Command::Inspect(_)
                | Command::Export(_)
                | Command::Status(_)
                | Command::Camera(cli::camera::CameraCommand::List { .. })
                | Command::Camera(cli::camera::CameraCommand::Info { .. })
                | Command::Locate(_)
                | Command::Calibrate(_)
                | Command::Targets(_)
                | Command::Bench(_)
        )
    }
}

fn main() -> ExitCode {
    // `--json` promises one JSON object on stdout, also when the command fails.
    let json = std::env::args_os().any(|a| a == "--json");
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) if json && e.use_stderr() => {
            let detail = e.render().to_string();
            let message = detail
                .lines()
                .next()
                .unwrap_or_default()
                .trim_start_matches("error: ")
                .to_owned();
            let j = serde_json::json!({"error": {"message": message, "usage": detail}});
            let _ = std::io::Write::write_all(&mut std::io::stdout(), format!("{j}\n").as_bytes());
            return ExitCode::from(2);
        }
        Err(e) => e.exit(),
    };
    cli::init_logging(cli.global.verbose, matches!(cli.command, Command::Run(_)));
    // Commands that run until stopped finish cleanly on Ctrl-C / SIGTERM (close the recording,
    // print their summary); the others keep the default, so that a signal ends them at once.
    if cli.command.runs_until_stopped() {
        cli::install_stop_handler();
    }
    let result = match cli.command {
        Command::Bus(c) => cli::bus::run(&cli.global, c),
        Command::Status(a) => cli::status::status(&cli.global, a),
        Command::Record(a) => cli::record::record(&cli.global, a),
        Command::Replay(a) => cli::record::replay(&cli.global, a),
        Command::Inspect(a) => cli::record::inspect(a),
        Command::View(a) => cli::view::view(&cli.global, a),
        Command::Export(a) => cli::view::export(a),
        Command::Platform(a) => cli::devices::platform(&cli.global, a),
        Command::Imu(a) => cli::devices::imu(&cli.global, a),
        Command::Camera(c) => cli::camera::run(&cli.global, c),
        Command::Plc(c) => cli::plc::run(&cli.global, c),
        #[cfg(feature = "sim")]
        Command::Mock(c) => cli::mock::run(&cli.global, c),
        #[cfg(feature = "sim")]
        Command::Sim(a) => cli::sim::sim(&cli.global, a),
        Command::Fusion(a) => cli::fusion::fusion(&cli.global, a),
        Command::Run(a) => cli::run::run(&cli.global, a),
        Command::Gateway(c) => cli::gateway::run(&cli.global, c),
        Command::Vision(a) => cli::visionnode::vision_node(&cli.global, a),
        #[cfg(feature = "sim")]
        Command::Render(a) => cli::vision::render_cmd(a),
        Command::Locate(a) => cli::vision::locate_cmd(a),
        Command::Calibrate(c) => cli::calibrate::run(c),
        Command::Targets(c) => cli::targets::run(c),
        Command::Bench(c) => cli::bench::run(&cli.global, c),
        Command::BenchBusReceiver(a) => cli::bench::receiver(&cli.global, a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if cli::is_broken_pipe(&e) => ExitCode::SUCCESS,
        Err(e) => {
            let exit = e.downcast_ref::<cli::ExitWith>();
            let reported =
                e.downcast_ref::<cli::Reported>().is_some() || exit.is_some_and(|x| x.reported);
            if json && !reported {
                let j = cli::error_json(&e);
                let _ =
                    std::io::Write::write_all(&mut std::io::stdout(), format!("{j}\n").as_bytes());
            }
            let _ = std::io::Write::write_all(
                &mut std::io::stderr(),
                format!("error: {e:#}\n").as_bytes(),
            );
            exit.map_or(ExitCode::FAILURE, |x| ExitCode::from(x.code))
        }
    }
}
