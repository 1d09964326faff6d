//! `agvloc sim --realtime`: the simulated hall as a live source. Every simulated reading is
//! published on its bus topic when it would reach the bus (its event time plus the link's
//! latency), stamped with its event time on the host's monotonic clock: `platform/state`,
//! `imu/sample`, `plc/wheels`, `odometry/twist`, `vision/pose`, the fused `fusion/pose` at the
//! IMU's rate, and `health`. With `--frames-hz F`, also `camera/frame`: the LED target rendered
//! from the camera's true pose at F frames a second, on a thread of its own (a frame the
//! renderer is still busy with is skipped, never waited for) — a picture for `agvloc view`,
//! not the frames `vision/pose` came from (that is the sensor model's, as in `sim`).

use super::{live_bus, stop_requested, Global};
use agvloc_bus::payload::ImuSample;
use agvloc_bus::topic::{
    FusionPoseTopic, ImuSampleTopic, OdometryTwistTopic, PlatformStateTopic, PlcWheelsTopic,
    VisionPoseTopic,
};
use agvloc_fusion::kinematics::OdometryConfig;
use agvloc_fusion::node::{FusionCore, Message};
use agvloc_mocks::calibration::{calibrated_agv, Method, Procedure};
use agvloc_mocks::sensors::{Reading, SensorModel};
use agvloc_mocks::sim::{arrival_ns, kinematic_recording, Pipelines, Scenario};
use agvloc_protocols::plc_telegram::Telegram;
use agvloc_runtime::convert::{pose_payload, twist_message, vision_message};
use agvloc_runtime::{Counters, HealthReporter};
use anyhow::bail;
use std::time::Duration;

/// Plays a kinematic scenario onto the bus at real-time pace.
pub fn realtime(
    global: &Global,
    scenario: Scenario,
    seed: u64,
    duration_s: Option<f64>,
    frames_hz: f64,
) -> anyhow::Result<()> {
    if scenario == Scenario::PaperStatic {
        bail!("--realtime plays a driving scenario: paper-kinematic or target-loss");
    }
    // The AGV calibrated by agvloc's procedure, as deployed.
    let agv = calibrated_agv(
        &scenario.model(&SensorModel::default(), seed),
        Method::Agvloc,
        &Procedure::default(),
        seed,
    )?;
    let (rec, end_s) = kinematic_recording(scenario, &agv, duration_s);
    let rec = std::sync::Arc::new(rec);
    let pipelines = Pipelines::for_agv(&agv);
    let mut schedule: Vec<_> = rec
        .events
        .iter()
        .map(|e| (arrival_ns(e, &pipelines), e))
        .collect();
    schedule.sort_by_key(|s| s.0);

    let bus = live_bus(global, "sim")?;
    let mut platform = bus.publisher::<PlatformStateTopic>()?;
    let mut imu = bus.publisher::<ImuSampleTopic>()?;
    let mut wheels = bus.publisher::<PlcWheelsTopic>()?;
    let mut twist = bus.publisher::<OdometryTwistTopic>()?;
    let mut vision = bus.publisher::<VisionPoseTopic>()?;
    let mut fused = bus.publisher::<FusionPoseTopic>()?;
    let mut health = HealthReporter::new(&bus, "sim")?;
    let mut core = FusionCore::new(pipelines.agvloc_node(rec.mounting));
    let odometry = OdometryConfig::default();
    let clock = bus.clock().clone();
    let t0 = clock.now_ns();
    let frames = (frames_hz > 0.0)
        .then(|| camera_thread(&global.domain, rec.clone(), agv.model.focal_px, seed))
        .transpose()?;
    let frame_period_ns = if frames_hz > 0.0 {
        (1e9 / frames_hz) as u64
    } else {
        u64::MAX
    };
    let mut next_frame_ns = 0u64;
    eprintln!(
        "sim: playing {scenario} (seed {seed}, {end_s:.0} s) on bus domain `{}`; Ctrl-C stops",
        global.domain
    );
    let (mut published, mut seq) = (0u64, 0u32);
    for (arrival, e) in schedule {
        let due = t0 + arrival;
        loop {
            if stop_requested() {
                return Ok(());
            }
            let now = clock.now_ns();
            if now >= due {
                break;
            }
            // Sleep in short steps so that Ctrl-C is prompt and new subscribers connect.
            platform.update_connections()?;
            std::thread::sleep(Duration::from_nanos((due - now).min(5_000_000)));
        }
        let t = t0 + e.t_ns;
        let message = match e.reading {
            Reading::Platform(a) => {
                platform.publish(t, &super::simrecord::simulated_head(a))?;
                None
            }
            Reading::YawRate(w) => {
                imu.publish(
                    t,
                    &ImuSample {
                        yaw_rate_radps: w,
                        ..ImuSample::default()
                    },
                )?;
                Some(Message::YawRate {
                    t_ns: t,
                    omega_radps: w,
                })
            }
            Reading::Wheels {
                steer_rad,
                speed_mps,
            } => {
                seq = seq.wrapping_add(1);
                let tel = Telegram {
                    seq,
                    plc_time_ms: (e.t_ns / 1_000_000) as u32,
                    steer_deg: steer_rad.map(|r| r.to_degrees() as f32),
                    speed_mps: speed_mps.map(|s| s as f32),
                    ..Telegram::default()
                };
                wheels.publish(t, &agvloc_plc::wheels(&tel))?;
                let p = agvloc_plc::twist(&tel, &rec.geometry, &odometry);
                twist.publish(t, &p)?;
                twist_message(t, &p)
            }
            Reading::Vision {
                frame,
                camera,
                target,
                pose,
                cov,
            } => {
                if let Some((tx, _)) = &frames {
                    if e.t_ns >= next_frame_ns {
                        next_frame_ns = e.t_ns.saturating_add(frame_period_ns);
                        // Busy rendering the last one: this one is skipped.
                        let _ = tx.try_send((t, e.t_ns));
                    }
                }
                let p = super::simrecord::simulated_vision(frame, camera, target, &pose, &cov);
                vision.publish(t, &p)?;
                Some(vision_message(t, &p, &rec.placements))
            }
        };
        published += 1;
        if let Some(m) = message {
            if let Ok(Some(est)) = core.push(m) {
                fused.publish(est.t_ns, &pose_payload(&est, 16))?;
                published += 1;
            }
        }
        let s = core.stats();
        health.tick(
            clock.now_ns(),
            &Counters {
                connected: true,
                messages_in: s.messages,
                messages_out: published,
                errors: s.errors,
                last_error_code: 0,
            },
        )?;
    }
    eprintln!("sim: done, {published} messages published");
    if let Some((tx, handle)) = frames {
        drop(tx);
        handle
            .join()
            .map_err(|_| anyhow::anyhow!("the camera thread panicked"))??;
    }
    Ok(())
}

type FrameRequests = std::sync::mpsc::SyncSender<(u64, u64)>;
type CameraThread = std::thread::JoinHandle<anyhow::Result<()>>;

/// The thread that renders and publishes `camera/frame`: given (host event time, run time).
fn camera_thread(
    domain: &str,
    rec: std::sync::Arc<agvloc_mocks::sensors::Recording>,
    focal_px: f64,
    seed: u64,
) -> anyhow::Result<(FrameRequests, CameraThread)> {
    use agvloc_bus::payload::{FrameHeader, MsgHeader, PIXEL_FORMAT_MONO8};
    let (tx, rx) = std::sync::mpsc::sync_channel::<(u64, u64)>(1);
    let domain = domain.to_owned();
    let handle = std::thread::Builder::new()
        .name("sim-camera".into())
        .spawn(move || -> anyhow::Result<()> {
            let clock: std::sync::Arc<dyn agvloc_bus::clock::Clock> =
                std::sync::Arc::new(agvloc_bus::clock::MonotonicClock);
            let bus: agvloc_bus::Bus = agvloc_bus::Bus::open(&domain, "sim-camera", clock)?;
            let target = agvloc_mocks::calibration::hall_target();
            let mut publisher = None;
            for (k, (t, t_run)) in rx.iter().enumerate() {
                let f = agvloc_mocks::sensors::camera_frame(
                    &rec,
                    &target,
                    focal_px,
                    t_run,
                    seed.wrapping_mul(1_000_003).wrapping_add(k as u64),
                );
                let p = match &mut publisher {
                    Some(p) => p,
                    None => publisher.insert(bus.frame_publisher(f.pixels.len())?),
                };
                let header = FrameHeader {
                    msg: MsgHeader {
                        t_event_ns: t,
                        ..MsgHeader::default()
                    },
                    width: f.width as u32,
                    height: f.height as u32,
                    pixel_format: PIXEL_FORMAT_MONO8,
                    exposure_us: 2000.0,
                    ..FrameHeader::default()
                };
                p.publish(header, &f.pixels)?;
            }
            Ok(())
        })?;
    Ok((tx, handle))
}
