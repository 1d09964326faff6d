//! `agvloc sim --realtime`: the simulated hall as a live source. Every simulated reading is
//! published on its bus topic when it would reach the bus (its event time plus the link's
//! latency), stamped with its event time on the host's monotonic clock: `platform/state`,
//! `imu/sample`, `plc/wheels`, `odometry/twist`, `vision/pose`, the fused `fusion/pose` at the
//! IMU's rate, and `health`. (`camera/frame` and `vision/blobs` need the LED renderer.)

use super::{live_bus, stop_requested, Global};
use agvloc_bus::payload::{ImuSample, PlatformState};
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
use agvloc_runtime::convert::{pose_payload, twist_message, vision_message, vision_payload};
use agvloc_runtime::{Counters, HealthReporter};
use anyhow::bail;
use std::time::Duration;

/// Plays a kinematic scenario onto the bus at real-time pace.
pub fn realtime(
    global: &Global,
    scenario: Scenario,
    seed: u64,
    duration_s: Option<f64>,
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
                let deg = a.to_degrees().rem_euclid(360.0);
                platform.publish(
                    t,
                    &PlatformState {
                        angle_deg: deg,
                        target_angle_deg: deg,
                        moving: 0,
                        faults: 0,
                    },
                )?;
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
            Reading::Vision { frame, pose, cov } => {
                let p = vision_payload(&pose, &cov, 16, frame as u32);
                vision.publish(t, &p)?;
                Some(vision_message(t, &p))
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
    Ok(())
}
