//! `agvloc bench …`: benchmarks of the hot paths.
//!
//! `bench bus` measures publish → receive latency between two processes: this process
//! publishes, a child process (`agvloc __bench-bus-receiver`) busy-polls and measures, on the
//! host's monotonic clock that both share, the time from a message's publish stamp (taken just
//! before the send, after the frame was written into shared memory) to its reception.

use super::{live_bus, print_json, Global};
use agvloc_bus::clock::{Clock, MonotonicClock};
use agvloc_bus::payload::{FrameHeader, VisionPose, PIXEL_FORMAT_MONO8};
use agvloc_bus::topic::VisionPoseTopic;
use anyhow::Context;
use serde_json::json;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

/// Benchmarks.
#[derive(Debug, clap::Subcommand)]
pub enum BenchCommand {
    /// Publish → receive latency of a 2560×2048 Mono8 frame and of a pose, between two
    /// processes; a frame's publishing cost copied into the bus, and sent from a loan the
    /// camera wrote in place (the zero-copy camera path).
    Bus(BusBenchArgs),
    /// One SR-CDKF predict + update on the AGV's model (pose state, body-twist input, vision
    /// pose measurement), and one 10-frame VLPO window solve, one core.
    Fusion(FusionBenchArgs),
    /// The gateway: request → response latency of the register map and the age of the pose
    /// it serves, for a 10 Hz poller alone and with 100 idle and 10 aggressive clients.
    Gateway(GatewayBenchArgs),
    /// Blob detection (full frame and ROI), correspondence, PnP and the whole locate, one
    /// frame, one core (pin it: `taskset -c 1`).
    Vision(super::vision::VisionBenchArgs),
    /// The live view: one camera frame made a small annotated JPEG (whole frame and sensor
    /// window) and one fused pose converted and encoded, one core.
    View(super::view::ViewBenchArgs),
}

/// Options of `agvloc bench gateway`.
#[derive(Debug, clap::Args)]
pub struct GatewayBenchArgs {
    /// Polls per scenario.
    #[arg(long, default_value_t = 100)]
    requests: u32,
    /// The poller's rate, Hz.
    #[arg(long, value_parser = super::args::positive_f64, default_value_t = 10.0)]
    poll_hz: f64,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Options of `agvloc bench fusion`.
#[derive(Debug, clap::Args)]
pub struct FusionBenchArgs {
    /// Batches to time (each of --batch steps).
    #[arg(long, default_value_t = 200)]
    batches: u32,
    /// Steps per batch.
    #[arg(long, default_value_t = 1000)]
    batch: u32,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Options of `agvloc bench bus`.
#[derive(Debug, clap::Args)]
pub struct BusBenchArgs {
    /// Frames to send.
    #[arg(long, default_value_t = 300)]
    frames: u32,
    /// Poses to send.
    #[arg(long, default_value_t = 3000)]
    poses: u32,
    /// Frame width, pixels.
    #[arg(long, default_value_t = 2560)]
    width: u32,
    /// Frame height, pixels.
    #[arg(long, default_value_t = 2048)]
    height: u32,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Options of the receiving process.
#[derive(Debug, clap::Args)]
pub struct ReceiverArgs {
    /// Frames to expect.
    #[arg(long)]
    frames: u32,
    /// Poses to expect (the last one, marked, ends the run).
    #[arg(long)]
    poses: u32,
}

/// Runs a `bench` subcommand.
pub fn run(global: &Global, cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Bus(a) => bench_bus(global, a),
        BenchCommand::Gateway(a) => bench_gateway(a),
        BenchCommand::Fusion(a) => bench_fusion(a),
        BenchCommand::Vision(a) => super::vision::bench_vision(a),
        BenchCommand::View(a) => super::view::bench_view(a),
    }
}

fn bench_fusion(a: FusionBenchArgs) -> anyhow::Result<()> {
    use agvloc_fusion::kinematics::Twist;
    use agvloc_fusion::motion::propagate;
    use agvloc_fusion::sr_cdkf::SrCdkf;
    use nalgebra::{Matrix3, Vector3};
    anyhow::ensure!(
        a.batches > 0 && a.batch > 0,
        "--batches and --batch must be positive"
    );
    // The paper's noise (standard deviations of 2 mm, 2 mm, 0.002 rad).
    let sq = Matrix3::from_diagonal(&Vector3::new(0.002, 0.002, 0.002));
    let sr = sq;
    let mut f = SrCdkf::new(Vector3::new(10.0, 5.0, 0.3), sq * 5.0, [false, false, true]);
    let twist = Twist {
        vx_mps: 0.5,
        vy_mps: 0.05,
        omega_radps: 0.05,
    };
    let clock = MonotonicClock;
    let mut per_step_us = Vec::with_capacity(a.batches as usize);
    let mut truth = f.x;
    for _ in 0..a.batches {
        let t0 = clock.now_ns();
        for _ in 0..a.batch {
            truth = propagate(&truth, &twist, 0.1, &Vector3::zeros());
            f.predict::<3, 6, 12>(&sq, |x, w| propagate(x, &twist, 0.1, w))?;
            f.update::<3, 3, 6, 12>(&truth, &[false, false, true], &sr, 16.0, |x, n| x + n)?;
        }
        per_step_us.push((clock.now_ns() - t0) as f64 * 1e-3 / f64::from(a.batch));
    }
    // One 10-frame VLPO solve: a window along a curve, 2 mm vision, 0.5 mm odometry.
    use agvloc_fusion::vlpo::{Frame, Vlpo, VlpoConfig};
    let frames: Vec<Frame> = (0..10)
        .map(|i| {
            let t = f64::from(i) * 0.2;
            let p = Vector3::new(5.0 + 0.4 * t, 2.0 + 0.1 * t * t, 3.0 + 0.15 * t);
            let q = Vector3::new(
                5.0 + 0.4 * (t + 0.2),
                2.0 + 0.1 * (t + 0.2).powi(2),
                3.0 + 0.15 * (t + 0.2),
            );
            let (s, c) = p[2].sin_cos();
            let d = q - p;
            Frame {
                vision: p + Vector3::new(0.0015, -0.001, 0.0002) * f64::from(i % 3),
                vision_cov: Matrix3::from_diagonal(&Vector3::new(4e-6, 4e-6, 1e-8)),
                motion: Vector3::new(c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]),
                motion_cov: Matrix3::from_diagonal(&Vector3::new(2.5e-7, 2.5e-7, 2.5e-9)),
            }
        })
        .collect();
    let mut vlpo = Vlpo::new(VlpoConfig::default());
    let mut vlpo_us = Vec::with_capacity(a.batches as usize);
    for _ in 0..a.batches {
        let t0 = clock.now_ns();
        let sol = vlpo.solve(&frames)?;
        vlpo_us.push((clock.now_ns() - t0) as f64 * 1e-3);
        anyhow::ensure!(sol.converged, "the VLPO benchmark window did not converge");
    }
    let out = json!({
        "srcdkf_step_us": percentiles(per_step_us),
        "vlpo_window_us": percentiles(vlpo_us),
        "vlpo_window_frames": frames.len(),
        "steps": u64::from(a.batches) * u64::from(a.batch),
        "final_error_m": (f.x - truth).fixed_rows::<2>(0).norm(),
    });
    if a.json {
        print_json(&out)
    } else {
        outln!("{}", serde_json::to_string_pretty(&out)?);
        Ok(())
    }
}

/// Marks the last pose of a run.
const END_MARK: u32 = u32::MAX;

fn percentiles(mut v: Vec<f64>) -> serde_json::Value {
    if v.is_empty() {
        return json!(null);
    }
    v.sort_by(f64::total_cmp);
    // Nanosecond resolution is all the clock has: round to it.
    let at = |q: f64| (v[((v.len() - 1) as f64 * q).round() as usize] * 1e3).round() / 1e3;
    json!({"p50": at(0.5), "p90": at(0.9), "p99": at(0.99), "min": at(0.0), "max": at(1.0), "n": v.len()})
}

fn bench_gateway(a: GatewayBenchArgs) -> anyhow::Result<()> {
    let r = agvloc_gateway::bench::run(a.requests, a.poll_hz)
        .context("the gateway benchmark failed")?;
    if a.json {
        return print_json(&serde_json::to_value(r)?);
    }
    for (name, s) in [("alone", r.alone), ("loaded", r.loaded)] {
        outln!(
            "{name:<7} latency p50 {:>7.1} µs  p99 {:>7.1} µs  max {:>8.1} µs | pose age p50 {:>8.1} µs  p99 {:>8.1} µs | aggressive {:.0}/s ({:.0}/s busy)",
            s.latency.p50_us,
            s.latency.p99_us,
            s.latency.max_us,
            s.pose_age.p50_us,
            s.pose_age.p99_us,
            s.aggressive_answered_per_s,
            s.aggressive_busy_per_s
        );
    }
    Ok(())
}

fn bench_bus(global: &Global, a: BusBenchArgs) -> anyhow::Result<()> {
    // A private domain per run, so a running system is never disturbed.
    let domain = format!("bench{}", std::process::id());
    let g = Global {
        domain: domain.clone(),
        verbose: global.verbose,
    };
    let bus = live_bus(&g, "bench-publisher")?;
    let frame_bytes = (a.width as usize) * (a.height as usize);
    let mut frames = bus.frame_publisher(frame_bytes)?;
    let mut poses = bus.publisher::<VisionPoseTopic>()?;

    let exe = std::env::current_exe().context("cannot find the agvloc executable")?;
    let mut child = Command::new(exe)
        .args(["--domain", &domain, "__bench-bus-receiver"])
        .args([
            "--frames",
            &(2 * a.frames).to_string(),
            "--poses",
            &a.poses.to_string(),
        ])
        .stdout(Stdio::piped())
        .stdin(Stdio::null())
        .spawn()
        .context("cannot start the receiving process")?;
    let stdout = child.stdout.take().context("no stdout from the receiver")?;
    let mut lines = BufReader::new(stdout).lines();
    let ready = lines.next().transpose()?.unwrap_or_default();
    anyhow::ensure!(ready == "ready", "the receiver did not start: {ready:?}");
    while frames.subscribers() == 0 || poses.subscribers() == 0 {
        bus.wait(Duration::from_millis(1));
    }

    let clock = MonotonicClock;
    let mut pixels = vec![0u8; frame_bytes];
    for (i, p) in pixels.iter_mut().enumerate() {
        *p = (i % 7) as u8; // not all zero, so that no page is left untouched
    }
    let header = FrameHeader {
        width: a.width,
        height: a.height,
        pixel_format: PIXEL_FORMAT_MONO8,
        exposure_us: 300.0,
        ..Default::default()
    };
    let bar = indicatif::ProgressBar::new(u64::from(2 * a.frames + a.poses));
    if a.json {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut copy_us = Vec::new();
    for k in 0..a.frames {
        pixels[0] = k as u8;
        let t0 = clock.now_ns();
        let mut h = header;
        h.msg.t_event_ns = t0;
        let sent = frames.publish(h, &pixels)?;
        copy_us.push((sent.msg.t_publish_ns - t0) as f64 * 1e-3);
        // 10 ms apart: a 100 Hz camera, and time for the receiver to release the sample.
        bus.wait(Duration::from_millis(10));
        bar.inc(1);
    }
    // The camera's path: the frame is written in place into a loaned sample (by the camera's
    // stream, not timed here: the NIC or USB controller writes it) and sent as it is.
    let mut send_us = Vec::new();
    for k in 0..a.frames {
        pixels[0] = k as u8;
        let loan = frames.loan(frame_bytes)?;
        let written = loan.write_from(&pixels)?;
        let t0 = clock.now_ns();
        let mut h = header;
        h.msg.t_event_ns = t0;
        let sent = frames.send_loan(written, h)?;
        send_us.push((sent.msg.t_publish_ns - t0) as f64 * 1e-3);
        bus.wait(Duration::from_millis(10));
        bar.inc(1);
    }
    for k in 0..a.poses {
        let pose = VisionPose {
            leds_used: if k + 1 == a.poses { END_MARK } else { 16 },
            ..Default::default()
        };
        poses.publish(clock.now_ns(), &pose)?;
        bus.wait(Duration::from_micros(500));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let report = lines
        .next()
        .transpose()?
        .context("the receiver ended without a report")?;
    let status = child.wait()?;
    anyhow::ensure!(status.success(), "the receiver failed: {status}");
    let mut r: serde_json::Value =
        serde_json::from_str(&report).context("the receiver's report is not JSON")?;
    r["frame_bytes"] = json!(frame_bytes);
    r["frame_copy_us"] = percentiles(copy_us);
    r["frame_zero_copy_send_us"] = percentiles(send_us);
    r["frames_sent"] = json!(2 * a.frames);
    r["poses_sent"] = json!(a.poses);
    if a.json {
        print_json(&r)
    } else {
        outln!("{}", serde_json::to_string_pretty(&r)?);
        Ok(())
    }
}

/// The receiving process: busy-polls both topics and reports latencies as one JSON line.
pub fn receiver(global: &Global, a: ReceiverArgs) -> anyhow::Result<()> {
    let bus = live_bus(global, "bench-receiver")?;
    let frames = bus.frame_subscriber()?;
    let poses = bus.subscriber::<VisionPoseTopic>()?;
    outln!("ready");
    let clock = MonotonicClock;
    let (mut frame_us, mut pose_us) = (Vec::new(), Vec::new());
    let mut checksum = 0u64;
    'run: loop {
        if let Some(f) = frames.receive()? {
            let now = clock.now_ns();
            frame_us.push(now.saturating_sub(f.header().msg.t_publish_ns) as f64 * 1e-3);
            // Touch the pixels, as a consumer would (outside the timed span).
            checksum += u64::from(f.pixels()[0]) + u64::from(f.pixels()[f.pixels().len() - 1]);
        }
        while let Some(p) = poses.receive()? {
            let now = clock.now_ns();
            pose_us.push(now.saturating_sub(p.header.t_publish_ns) as f64 * 1e-3);
            if p.payload.leds_used == END_MARK {
                break 'run;
            }
        }
    }
    let out = json!({
        "frames_received": frame_us.len(),
        "poses_received": pose_us.len(),
        "frames_expected": a.frames,
        "poses_expected": a.poses,
        "frame_us": percentiles(frame_us),
        "pose_us": percentiles(pose_us),
        "checksum": checksum,
    });
    outln!("{}", serde_json::to_string(&out)?);
    Ok(())
}
