//! `agvloc fusion`: the fusion node. Subscribes `odometry/twist`, `imu/sample` and
//! `vision/pose`, runs [`FusionCore`] (the estimator of docs/design.md §3.10–3.12) and publishes
//! `fusion/pose` at a fixed rate of message time.
//!
//! Messages of the three topics are merged in the order they were published (their header's
//! publish time, which a replay keeps), through a short reorder window, so that the same
//! messages always give the same poses, live or replayed.

use super::{live_bus, print_json, stop_requested, Global, HealthReporter};
use agvloc_bus::payload::MsgHeader;
use agvloc_bus::payload::{
    FusionPose, OdometryTwist, VisionPose, STATE_DEAD_RECKONING, STATE_LOST, STATE_TRACKING,
};
use agvloc_bus::topic::{FusionPoseTopic, ImuSampleTopic, OdometryTwistTopic, VisionPoseTopic};
use agvloc_fusion::estimator::{Estimate, EstimatorConfig, Validity};
use agvloc_fusion::kinematics::Twist;
use agvloc_fusion::mounting::Mounting;
use agvloc_fusion::node::{FusionCore, Message, VisionCorrelation};
use agvloc_plc::TWIST_INVALID;
use anyhow::bail;
use nalgebra::{Matrix3, Vector3};
use serde_json::json;
use std::time::{Duration, Instant};

/// Options of `agvloc fusion`.
#[derive(Debug, clap::Args)]
pub struct FusionArgs {
    /// Output rate of `fusion/pose`, Hz (at least 10; up to the IMU's rate is useful).
    #[arg(value_parser = super::args::positive_f64, long, default_value_t = 10.0)]
    rate_hz: f64,
    /// The camera's rotation centre on the AGV, forward and left of the control centre, mm
    /// (the control-centre calibration).
    #[arg(
        long,
        default_value = "2830,0",
        value_name = "X_MM,Y_MM",
        conflicts_with = "calibration"
    )]
    rotation_centre_mm: String,
    /// Or: calibration.toml from `agvloc calibrate control-centre`, whose
    /// `rotation_centre_body_mm` is the rotation centre's place.
    #[arg(long)]
    calibration: Option<std::path::PathBuf>,
    /// The mount's vibration, position σ in mm, added to every vision covariance (measure it
    /// with the AGV standing: the spread of vision/pose beyond its own covariance).
    #[arg(value_parser = super::args::non_negative_f64, long, default_value_t = 0.0)]
    vision_vibration_mm: f64,
    /// The mount's vibration, yaw σ in degrees, added likewise.
    #[arg(value_parser = super::args::non_negative_f64, long, default_value_t = 0.0)]
    vision_vibration_deg: f64,
    /// How vision's errors are correlated in time: the SHARE (0..1) of a frame's variance that
    /// follows a Gauss–Markov process with time constant TAU_S (measure both with the AGV
    /// standing, from the autocorrelation of vision/pose; docs/fusion.md). Frames then count
    /// for what they are worth together. Default: independent frames.
    #[arg(long, default_value = "0,0", value_name = "SHARE,TAU_S")]
    vision_correlation: String,
    /// Process noise beyond what the twist's own covariance and the gyro's noise say:
    /// position σ in mm per √s and yaw σ in degrees per √s (docs/fusion.md).
    /// Default: 0.5 mm/√s and 0.1 mrad/√s.
    #[arg(long, value_name = "POS_MM,YAW_DEG")]
    process_noise: Option<String>,
    /// The tyres' scale error range, percent (the odometry's scale is a state with this σ
    /// before vision has seen the AGV move; 0: the speeds are taken at their word).
    #[arg(value_parser = super::args::non_negative_f64, long, default_value_t = 3.0)]
    tyre_scale_range_pct: f64,
    /// Stop after this many poses.
    #[arg(long)]
    count: Option<u64>,
    /// At the end, print the counters as one JSON object.
    #[arg(long)]
    json: bool,
}

/// Parses "X,Y" millimetres into a mounting.
pub fn parse_mounting(s: &str) -> anyhow::Result<Mounting> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [x, y] = parts[..] else {
        bail!("--rotation-centre-mm wants X_MM,Y_MM, not `{s}`");
    };
    let num = |v: &str| -> anyhow::Result<f64> {
        match v.parse::<f64>() {
            Ok(n) if n.is_finite() && n.abs() < 20_000.0 => Ok(n),
            _ => bail!("--rotation-centre-mm: `{v}` is not a distance in mm within ±20 m"),
        }
    };
    Ok(agvloc_fusion::node::mounting_from_mm(num(x)?, num(y)?))
}

/// The estimator's settings from `--process-noise POS_MM,YAW_DEG` and
/// `--tyre-scale-range-pct`.
pub fn estimator_config(
    process_noise: Option<&str>,
    tyre_pct: f64,
) -> anyhow::Result<EstimatorConfig> {
    let mut e = EstimatorConfig::default();
    if !(tyre_pct.is_finite() && (0.0..=20.0).contains(&tyre_pct)) {
        bail!("--tyre-scale-range-pct must be between 0 and 20, not {tyre_pct}");
    }
    e.scale.estimate = tyre_pct > 0.0;
    e.scale.initial_sd = tyre_pct / 100.0;
    let Some(process_noise) = process_noise else {
        return Ok(e);
    };
    let [pos_mm, yaw_deg] = pair(process_noise, "--process-noise", "POS_MM,YAW_DEG")?;
    if !((1e-6..=1000.0).contains(&pos_mm) && (1e-8..=10.0).contains(&yaw_deg)) {
        bail!(
            "--process-noise: position 1e-6..1000 mm/√s and yaw 1e-8..10 °/√s, not `{process_noise}`"
        );
    }
    let p = pos_mm * 1e-3;
    e.process_sd_per_sqrt_s = [p, p, yaw_deg.to_radians()];
    Ok(e)
}

/// The two numbers of a `flag`'s value written as `form` ("A,B").
fn pair(s: &str, flag: &str, form: &str) -> anyhow::Result<[f64; 2]> {
    super::args::number_pair(s, &[','], flag, form)
}

/// Parses "SHARE,TAU_S".
pub fn parse_correlation(s: &str) -> anyhow::Result<VisionCorrelation> {
    match pair(s, "--vision-correlation", "SHARE,TAU_S")? {
        [share, tau_s]
            if (0.0..=1.0).contains(&share)
                && tau_s.is_finite()
                && (0.0..=60.0).contains(&tau_s) =>
        {
            Ok(VisionCorrelation { share, tau_s })
        }
        _ => bail!("--vision-correlation wants SHARE (0..1),TAU_S (0..60 s), not `{s}`"),
    }
}

fn matrix(c: &[f64; 9]) -> Matrix3<f64> {
    Matrix3::from_row_slice(c)
}

fn row_major(m: &Matrix3<f64>) -> [f64; 9] {
    std::array::from_fn(|i| m[(i / 3, i % 3)])
}

/// The node message of an `odometry/twist` (none if the twist is flagged invalid).
/// `None` for a twist flagged invalid or holding a NaN/∞ (from a publisher that did not check).
pub fn twist_message(t_ns: u64, p: &OdometryTwist) -> Option<Message> {
    use agvloc_bus::wire::WireField;
    (p.flags & TWIST_INVALID == 0 && p.is_finite()).then_some(Message::Twist {
        t_ns,
        twist: Twist {
            vx_mps: p.vx_mps,
            vy_mps: p.vy_mps,
            omega_radps: p.omega_radps,
        },
        cov: matrix(&p.covariance),
        slip: p.flags & agvloc_plc::TWIST_SLIP != 0,
    })
}

/// The node message of a `vision/pose`.
pub fn vision_message(t_ns: u64, p: &VisionPose) -> Message {
    Message::Vision {
        t_ns,
        pose: Vector3::new(p.x_m, p.y_m, p.yaw_rad),
        cov: matrix(&p.covariance),
    }
}

/// The `vision/pose` payload of a rotation-centre pose.
pub fn vision_payload(
    pose: &Vector3<f64>,
    cov: &Matrix3<f64>,
    leds: u32,
    frame: u32,
) -> VisionPose {
    VisionPose {
        x_m: pose[0],
        y_m: pose[1],
        yaw_rad: pose[2],
        covariance: row_major(cov),
        reprojection_rms_px: 0.0,
        leds_used: leds,
        frame_seq: frame,
    }
}

/// The `fusion/pose` payload of an estimate.
pub fn pose_payload(e: &Estimate, leds_used: u32) -> FusionPose {
    FusionPose {
        x_m: e.pose[0],
        y_m: e.pose[1],
        yaw_rad: e.pose[2],
        covariance: row_major(&e.cov),
        vx_mps: e.twist.vx_mps,
        vy_mps: e.twist.vy_mps,
        omega_radps: e.twist.omega_radps,
        age_of_last_fix_ns: e.age_of_last_fix_ns.unwrap_or(u64::MAX),
        state: match e.validity {
            Validity::Initialising => agvloc_bus::payload::STATE_INITIALISING,
            Validity::Tracking => STATE_TRACKING,
            Validity::DeadReckoning => STATE_DEAD_RECKONING,
            Validity::Lost => STATE_LOST,
        },
        leds_used,
    }
}

/// The uncertainty a pose set by the PLC's command is given: 10 mm, 0.1° (the PLC says where
/// the AGV is, not how well it knows it).
const SET_POSE_SD_M: f64 = 0.010;
/// See [`SET_POSE_SD_M`].
const SET_POSE_SD_RAD: f64 = 0.1 * std::f64::consts::PI / 180.0;

/// Messages held until this much younger (publish time) than the newest, or the bus is idle.
const REORDER_NS: u64 = 20_000_000;
/// Publish times this far behind the newest seen mean a new stream, not late messages.
const RESTART_NS: u64 = 10_000_000_000;
/// Idle time after which everything held is processed.
const IDLE: Duration = Duration::from_millis(30);

/// Runs the fusion node.
pub fn fusion(global: &Global, a: FusionArgs) -> anyhow::Result<()> {
    if !(a.rate_hz.is_finite() && (10.0..=1000.0).contains(&a.rate_hz)) {
        bail!("--rate-hz must be between 10 and 1000, not {}", a.rate_hz);
    }
    let mounting = match &a.calibration {
        Some(p) => match agvloc_fusion::files::load_calibration(p)?.rotation_centre_body_m {
            Some(b) => Mounting {
                rotation_centre_body_m: b,
            },
            None => bail!(
                "{}: no rotation_centre_body_mm (run `agvloc calibrate control-centre` first)",
                p.display()
            ),
        },
        None => parse_mounting(&a.rotation_centre_mm)?,
    };
    for (name, v) in [
        ("--vision-vibration-mm", a.vision_vibration_mm),
        ("--vision-vibration-deg", a.vision_vibration_deg),
    ] {
        if !(v.is_finite() && (0.0..=1000.0).contains(&v)) {
            bail!("{name} must be between 0 and 1000, not {v}");
        }
    }
    let bus = live_bus(global, "fusion")?;
    let twist_sub = bus.subscriber::<OdometryTwistTopic>()?;
    let imu_sub = bus.subscriber::<ImuSampleTopic>()?;
    let vision_sub = bus.subscriber::<VisionPoseTopic>()?;
    let mut out = bus.publisher::<FusionPoseTopic>()?;
    let mut health = HealthReporter::new(&bus, "fusion")?;
    let config = agvloc_fusion::node::NodeSettings {
        rate_hz: a.rate_hz,
        mounting,
        vision_vibration_mm: a.vision_vibration_mm,
        vision_vibration_deg: a.vision_vibration_deg,
        vision_correlation: parse_correlation(&a.vision_correlation)?,
        estimator: estimator_config(a.process_noise.as_deref(), a.tyre_scale_range_pct)?,
    }
    .config();
    let mut core = FusionCore::new(config);
    // The PLC's commands through the gateway's command block (docs/gateway.md).
    let commands = bus.subscriber::<agvloc_bus::topic::GatewayCommandTopic>()?;
    let (mut resets, mut set_poses) = (0u64, 0u64);
    // (publish time, topic rank, seq) orders the merge.
    let mut held: Vec<((u64, u8, u64), Message, u32)> = Vec::new();
    let mut leds = 0u32;
    let mut published = 0u64;
    let mut skipped = 0u64;
    let (mut invalid_imu, mut invalid_vision) = (0u64, 0u64);
    let mut last_input = Instant::now();
    let mut seen_ns = 0u64;
    let key = |h: &MsgHeader, rank: u8| (h.t_publish_ns, rank, h.seq);
    'run: while !stop_requested() && a.count.is_none_or(|c| published < c) {
        let mut got = false;
        while let Some(m) = commands.receive()? {
            got = true;
            match m.payload.command {
                agvloc_bus::payload::COMMAND_RESET_FILTER => {
                    // Everything held or filtered so far is dropped: the filter starts again
                    // from the next vision fix, as at start.
                    tracing::warn!(seq = m.payload.sequence, "gateway: filter reset");
                    core = FusionCore::new(config);
                    held.clear();
                    seen_ns = 0;
                    resets += 1;
                }
                agvloc_bus::payload::COMMAND_SET_POSE => {
                    let c = m.payload;
                    let pose = Vector3::new(c.x_m, c.y_m, c.yaw_rad);
                    if pose.iter().all(|v| v.is_finite()) {
                        tracing::warn!(
                            seq = c.sequence,
                            x_m = c.x_m,
                            y_m = c.y_m,
                            "gateway: set pose"
                        );
                        let msg = Message::SetPose {
                            t_ns: m.header.t_event_ns,
                            pose,
                            cov: Matrix3::from_diagonal(&Vector3::new(
                                SET_POSE_SD_M * SET_POSE_SD_M,
                                SET_POSE_SD_M * SET_POSE_SD_M,
                                SET_POSE_SD_RAD * SET_POSE_SD_RAD,
                            )),
                        };
                        held.push((key(&m.header, 3), msg, 0));
                        set_poses += 1;
                    }
                }
                other => tracing::info!(command = other, "gateway command not for the fusion node"),
            }
        }
        while let Some(m) = twist_sub.receive()? {
            got = true;
            match twist_message(m.header.t_event_ns, &m.payload) {
                Some(msg) => held.push((key(&m.header, 0), msg, 0)),
                None => skipped += 1,
            }
        }
        while let Some(m) = imu_sub.receive()? {
            got = true;
            if !m.payload.yaw_rate_radps.is_finite() {
                invalid_imu += 1;
                continue;
            }
            let msg = Message::YawRate {
                t_ns: m.header.t_event_ns,
                omega_radps: m.payload.yaw_rate_radps,
            };
            held.push((key(&m.header, 1), msg, 0));
        }
        while let Some(m) = vision_sub.receive()? {
            got = true;
            if !agvloc_bus::wire::WireField::is_finite(&m.payload) {
                invalid_vision += 1;
                continue;
            }
            let msg = vision_message(m.header.t_event_ns, &m.payload);
            held.push((key(&m.header, 2), msg, m.payload.leds_used));
        }
        if got {
            last_input = Instant::now();
        }
        held.sort_by_key(|h| h.0);
        // Safe to release: what is REORDER_NS older than the newest message (sources publish
        // from several processes), and never newer than the newest seen by the previous pass.
        // Every message published before that one was in its queue when this pass began and
        // has been taken now, whatever the speed of the publisher (a replay as fast as
        // possible publishes many "milliseconds" of publish time in one pass).
        let held_newest = held.last().map_or(0, |h| h.0 .0);
        if held_newest > 0 && held_newest.saturating_add(RESTART_NS) < seen_ns {
            // Publish times far behind what was seen: a new source (a second replay), or the
            // seen time came from an outlier. Judge from what comes now.
            seen_ns = held_newest;
        }
        let newest = seen_ns.max(held_newest);
        let horizon = newest.saturating_sub(REORDER_NS).min(seen_ns);
        seen_ns = newest;
        let idle = last_input.elapsed() >= IDLE;
        let ready = if idle {
            held.len()
        } else {
            held.partition_point(|h| h.0 .0 <= horizon)
        };
        for (_, msg, n) in held.drain(..ready) {
            if let Message::Vision { .. } = msg {
                leds = n;
            }
            match core.push(msg) {
                Ok(Some(e)) => {
                    out.publish(e.t_ns, &pose_payload(&e, leds))?;
                    published += 1;
                    if a.count.is_some_and(|c| published >= c) {
                        break 'run;
                    }
                }
                Ok(None) => {}
                Err(e) => tracing::warn!("fusion: {e}"),
            }
        }
        let s = core.stats();
        health.tick(
            bus.clock().now_ns(),
            true,
            s.messages,
            s.outputs,
            s.errors + skipped + invalid_imu + invalid_vision,
        )?;
        if !got {
            out.update_connections()?;
            bus.wait(Duration::from_millis(1));
        }
    }
    if a.json {
        let s = core.stats();
        let e = core.estimator().stats();
        print_json(&json!({
            "messages": s.messages,
            "poses": published,
            "errors": s.errors,
            "invalid_twists": skipped,
            "invalid_imu": invalid_imu,
            "invalid_vision": invalid_vision,
            "resets": resets,
            "set_poses": set_poses,
            "vision_rejected": e.rejected,
            "late": e.late,
            "duplicates": e.duplicates,
            "too_old": e.too_old,
        }))?;
    }
    Ok(())
}
