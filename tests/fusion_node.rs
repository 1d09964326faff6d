//! The fusion node (`agvloc fusion`) in its own process on the real bus: fed the simulator's
//! odometry, IMU and vision messages, it publishes exactly the poses the fusion library
//! computes from the same messages (bit for bit), at the configured rate of message time.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use agvloc_bus::clock::MonotonicClock;
use agvloc_bus::payload::{ImuSample, OdometryTwist, VisionPose};
use agvloc_bus::topic::{FusionPoseTopic, ImuSampleTopic, OdometryTwistTopic, VisionPoseTopic};
use agvloc_bus::wire::Wire;
use agvloc_bus::{ipc, Bus};
use agvloc_fusion::estimator::EstimatorConfig;
use agvloc_fusion::kinematics::{solve, OdometryConfig};
use agvloc_fusion::mounting::Mounting;
use agvloc_fusion::node::{FusionCore, Message, NodeConfig};
use agvloc_mocks::calibration::{calibrated_agv, Method, Procedure};
use agvloc_mocks::sensors::{Reading, SensorModel};
use agvloc_mocks::sim::{arrival_ns, kinematic_recording, Pipelines, Scenario};
use common::{domain, wait_until, Agvloc, WATCHDOG};
use std::sync::Arc;
use std::time::Instant;

/// A message of the simulated sensors as it crosses the bus.
#[derive(Clone, Copy)]
enum Payload {
    Twist(OdometryTwist),
    Imu(ImuSample),
    Vision(VisionPose),
}

/// One message: arrival ns from the start, event ns on the bus clock, payload, and whether
/// the library publishes a pose once it has taken it.
type Simulated = (u64, u64, Payload, bool);

/// The simulator's odometry, IMU and vision messages of a 2 s kinematic run, in arrival order,
/// and the poses the fusion library computes from them in that order (the node's
/// `--vision-correlation 0.5,0.1`).
fn simulated_messages() -> (Vec<Simulated>, Vec<[f64; 3]>) {
    // The AGV as drawn (ideal hardware), so that the node's --rotation-centre-mm is exact.
    let agv = calibrated_agv(
        &SensorModel::default(),
        Method::Ideal,
        &Procedure::default(),
        5,
    )
    .unwrap();
    let (rec, _) = kinematic_recording(Scenario::PaperKinematic, &agv, Some(2.0));
    let p = Pipelines::default();
    let mut schedule: Vec<_> = rec.events.iter().map(|e| (arrival_ns(e, &p), e)).collect();
    schedule.sort_by_key(|s| s.0);
    let mut reference = FusionCore::new(NodeConfig {
        estimator: EstimatorConfig::default(),
        mounting: Mounting::forward(2.83),
        output_period_ns: 100_000_000,
        vision_extra_cov: nalgebra::Matrix3::zeros(),
        vision_vibration_at_m: 0.0,
        // As `--vision-correlation 0.5,0.1`: the simulator's vibration.
        vision_correlation: agvloc_fusion::node::VisionCorrelation {
            share: 0.5,
            tau_s: 0.1,
        },
        back: None,
    });
    // The twist of the wheels as they cross the bus (f32 degrees and speeds).
    let odometry_twist = |steer_rad: [f64; 4], speed_mps: [f64; 4]| {
        let steer = steer_rad.map(|r| f64::from(r.to_degrees() as f32).to_radians());
        let speed = speed_mps.map(|s| f64::from(s as f32));
        solve(&rec.geometry, steer, speed, &OdometryConfig::default())
    };
    // Base time: the bus carries host times; any offset works, the node only differences.
    let base = 1_000_000_000_000u64;
    let mut messages = Vec::new();
    let mut expected = Vec::new();
    for (arrival, e) in &schedule {
        let t_ns = base + e.t_ns;
        let (m, payload) = match e.reading {
            Reading::Wheels {
                steer_rad,
                speed_mps,
            } => {
                let o = odometry_twist(steer_rad, speed_mps);
                let twist = o.twist;
                let p = OdometryTwist {
                    vx_mps: twist.vx_mps,
                    vy_mps: twist.vy_mps,
                    omega_radps: twist.omega_radps,
                    covariance: std::array::from_fn(|i| o.covariance[(i / 3, i % 3)]),
                    flags: u32::from(o.slip),
                    ..OdometryTwist::default()
                };
                (
                    Message::Twist {
                        t_ns,
                        twist,
                        cov: o.covariance,
                        slip: o.slip,
                    },
                    Payload::Twist(p),
                )
            }
            Reading::YawRate(w) => (
                Message::YawRate {
                    t_ns,
                    omega_radps: w,
                },
                Payload::Imu(ImuSample {
                    yaw_rate_radps: w,
                    ..ImuSample::default()
                }),
            ),
            Reading::Vision { pose, cov, .. } => (
                Message::Vision {
                    t_ns,
                    camera: 0,
                    pose,
                    cov,
                    sight: None,
                },
                Payload::Vision(VisionPose {
                    x_m: pose[0],
                    y_m: pose[1],
                    yaw_rad: pose[2],
                    covariance: std::array::from_fn(|i| cov[(i / 3, i % 3)]),
                    leds_used: 16,
                    ..VisionPose::default()
                }),
            ),
            Reading::Platform(_) => continue,
        };
        let est = reference.push(m).unwrap();
        if let Some(est) = &est {
            expected.push([est.pose[0], est.pose[1], est.pose[2]]);
        }
        messages.push((*arrival, t_ns, payload, est.is_some()));
    }
    // 7 s of message time at 10 Hz, from the first vision fix on.
    assert!((69..=71).contains(&expected.len()), "{}", expected.len());
    (messages, expected)
}

/// `agvloc fusion` as the library reference is configured, ending after `poses` poses.
fn spawn_node(domain: &str, poses: usize, more: &[&str]) -> Agvloc {
    let count = poses.to_string();
    let mut args = vec![
        "fusion",
        "--vision-correlation",
        "0.5,0.1",
        "--count",
        &count,
        "--json",
    ];
    args.extend_from_slice(more);
    Agvloc::spawn(domain, &args)
}

/// The node's poses, taken from `poses` until `n` have come.
fn take_poses(
    poses: &agvloc_bus::Subscriber<ipc::Service, FusionPoseTopic>,
    n: usize,
    got: &mut Vec<(u64, agvloc_bus::payload::FusionPose)>,
) {
    let start = Instant::now();
    let want = got.len() + n;
    while got.len() < want {
        assert!(start.elapsed() < WATCHDOG, "watchdog: the node's poses");
        match poses.receive().unwrap() {
            Some(m) => got.push((m.header.t_event_ns, m.payload)),
            None => std::thread::sleep(std::time::Duration::from_millis(1)),
        }
    }
}

fn assert_poses_are(got: &[(u64, agvloc_bus::payload::FusionPose)], want: &[[f64; 3]]) {
    assert_eq!(got.len(), want.len());
    for ((t, p), w) in got.iter().zip(want) {
        assert_eq!([p.x_m, p.y_m, p.yaw_rad], *w, "pose at {t}");
        assert!(p.is_valid());
    }
}

#[test]
fn the_node_publishes_what_the_library_computes_from_the_same_messages() {
    let (messages, want) = simulated_messages();
    let d = domain("fusion");
    let bus = Bus::<ipc::Service>::open(&d, "test-sources", Arc::new(MonotonicClock)).unwrap();
    let mut twist = bus.publisher::<OdometryTwistTopic>().unwrap();
    let mut imu = bus.publisher::<ImuSampleTopic>().unwrap();
    let mut vision = bus.publisher::<VisionPoseTopic>().unwrap();
    let poses = bus.subscriber::<FusionPoseTopic>().unwrap();
    let mut node = spawn_node(&d, want.len(), &[]);
    wait_until("the node subscribes", || {
        twist.subscribers() == 1 && imu.subscribers() == 1 && vision.subscribers() == 1
    });
    // In 0.1 s slices of arrival time, each slice's poses awaited before the next (the
    // node's buffers hold a second of messages; this keeps them far from full).
    let mut got = Vec::new();
    let mut k = 0;
    while k < messages.len() {
        let slice = messages[k].0 / 100_000_000;
        let mut due = 0;
        while k < messages.len() && messages[k].0 / 100_000_000 == slice {
            let (_, t_ns, payload, pose) = messages[k];
            match payload {
                Payload::Twist(p) => twist.publish(t_ns, &p).map(drop).unwrap(),
                Payload::Imu(p) => imu.publish(t_ns, &p).map(drop).unwrap(),
                Payload::Vision(p) => vision.publish(t_ns, &p).map(drop).unwrap(),
            }
            due += usize::from(pose);
            k += 1;
        }
        take_poses(&poses, due, &mut got);
    }
    assert_poses_are(&got, &want);
    // Outputs 0.1 s apart in message time (at the first IMU sample past each tick).
    for pair in got.windows(2).skip(1) {
        let dt = pair[1].0 - pair[0].0;
        assert!((80_000_000..=120_000_000).contains(&dt), "{dt}");
    }
    let summary = node.next_json();
    assert_eq!(summary["poses"], want.len());
    assert_eq!(summary["errors"], 0);
    assert!(node.wait_success());
}

/// A recording replayed as fast as possible reaches a real consumer whole: `agvloc fusion`
/// fed by `agvloc replay --speed 0` publishes exactly the poses it publishes at `--speed 1`
/// (both the library's, bit for bit), although the recording is many times the node's
/// buffers (it used to receive 8–29 % of the messages at `--speed 0`).
#[test]
fn replay_as_fast_as_possible_loses_nothing_for_the_fusion_node() {
    let (messages, want) = simulated_messages();
    let dir = common::scratch_dir("lossless");
    let file = dir.join("sensors.mcap");
    let mut rec =
        agvloc_record::Recorder::create(&file, agvloc_record::RecorderOptions::default()).unwrap();
    let channels = ["odometry/twist", "imu/sample", "vision/pose"].map(|t| {
        rec.add_channel(&agvloc_record::bus_channel(t).unwrap())
            .unwrap()
    });
    let base = 2_000_000_000_000u64;
    let mut seq = [0u64; 3];
    for (k, (arrival, t_ns, payload, _)) in messages.iter().enumerate() {
        // Publish times strictly in the order the library took them.
        let t_publish = base + arrival + k as u64;
        let (i, body) = match payload {
            Payload::Twist(p) => (0, p.to_wire()),
            Payload::Imu(p) => (1, p.to_wire()),
            Payload::Vision(p) => (2, p.to_wire()),
        };
        let header = agvloc_bus::payload::MsgHeader {
            seq: seq[i],
            t_event_ns: *t_ns,
            t_publish_ns: t_publish,
        };
        seq[i] += 1;
        let mut bytes = header.to_wire();
        bytes.extend_from_slice(&body);
        rec.write(channels[i], t_publish, t_publish, bytes).unwrap();
    }
    rec.finish().unwrap();
    assert!(
        seq[1] > 4 * 64,
        "more IMU samples than the topic's buffer holds many times"
    );
    let f = file.to_str().unwrap();
    for speed in ["0", "1"] {
        let d = domain(&format!("lossless{speed}"));
        // The replay first: it creates the topics, without overflow.
        let mut replay = Agvloc::spawn(
            &d,
            &[
                "replay",
                f,
                "--speed",
                speed,
                "--wait-for-subscribers",
                "--json",
            ],
        );
        wait_until("the replay's topics exist", || {
            Bus::<ipc::Service>::list(&d).unwrap().len() >= 3
        });
        let bus = Bus::<ipc::Service>::open(&d, "test", Arc::new(MonotonicClock)).unwrap();
        let (_created, poses) = common::lossless_pose_reader(&bus);
        let mut node = spawn_node(&d, want.len(), &["--lossless"]);
        let mut got = Vec::new();
        take_poses(&poses, want.len(), &mut got);
        assert_poses_are(&got, &want);
        let summary = node.next_json();
        assert_eq!(summary["poses"], want.len(), "speed {speed}");
        // Every message up to the one that gave the last pose reached the node.
        let upto = messages.iter().rposition(|m| m.3).unwrap() + 1;
        assert_eq!(summary["messages"], upto, "speed {speed}: every message");
        assert!(node.wait_success());
        let replayed = replay.next_json();
        assert_eq!(replayed["messages"], messages.len());
        assert_eq!(replayed["overflowing_topics"].as_array().unwrap().len(), 0);
        assert!(replay.wait_success());
    }
}

#[test]
fn bad_settings_are_refused_before_the_node_starts() {
    let dir = common::scratch_dir("fusion-settings");
    let cal = dir.join("calibration.toml");
    // A calibration without the control-centre step has no mounting to give.
    std::fs::write(&cal, "yaw_offset_deg = 0.1\n").unwrap();
    let cal = cal.to_str().unwrap().to_owned();
    for (args, says) in [
        (
            vec!["fusion", "--calibration", cal.as_str()],
            "no rotation_centre_body_mm",
        ),
        (
            vec!["fusion", "--calibration", "/nonexistent/calibration.toml"],
            "/nonexistent/calibration.toml",
        ),
        (
            vec!["fusion", "--vision-correlation", "2,0.1"],
            "SHARE (0..1)",
        ),
        (
            vec!["fusion", "--vision-correlation", "half"],
            "SHARE,TAU_S",
        ),
        (
            vec!["fusion", "--process-noise", "NaN,0.01"],
            "--process-noise",
        ),
        (vec!["fusion", "--process-noise", "0.5"], "POS_MM,YAW_DEG"),
        (
            vec!["fusion", "--process-noise", "0,0.01"],
            "--process-noise",
        ),
        (
            vec!["fusion", "--tyre-scale-range-pct", "50"],
            "--tyre-scale-range-pct",
        ),
        // A back camera's chain: its vibration needs its rotation centre, and is checked.
        (
            vec!["fusion", "--back-vision-vibration-mm", "0.2"],
            "--back-rotation-centre-mm",
        ),
        (
            vec!["fusion", "--back-rotation-centre-mm", "-2830,NaN"],
            "--back-rotation-centre-mm",
        ),
        (
            vec![
                "fusion",
                "--back-rotation-centre-mm",
                "-2830,0",
                "--back-vision-correlation",
                "1.5,0.1",
            ],
            "--back-vision-correlation",
        ),
        // The chains' relation: both σ above 0 (or both 0), numbers, and a back chain.
        (
            vec![
                "fusion",
                "--back-rotation-centre-mm",
                "-2830,0",
                "--back-relation-sd",
                "1,0",
            ],
            "--back-relation-sd",
        ),
        (
            vec![
                "fusion",
                "--back-rotation-centre-mm",
                "-2830,0",
                "--back-relation-sd",
                "1,inf",
            ],
            "--back-relation-sd",
        ),
        (
            vec!["fusion", "--back-relation-sd", "1,0.01"],
            "--back-rotation-centre-mm",
        ),
        // The vibration at distance needs the targets, each placed once, in the hall, by id.
        (
            vec!["fusion", "--vision-vibration-at-m", "6"],
            "--targets FILE or --placement",
        ),
        (
            vec![
                "fusion",
                "--vision-vibration-at-m",
                "0.5",
                "--placement",
                "1,0,0,0",
            ],
            "vision-vibration-at-m",
        ),
        (vec!["fusion", "--placement", "0,0,0,0"], "1 ..= 65535"),
        (
            vec!["fusion", "--placement", "1,0,0"],
            "ID,X_M,Y_M,FACING_RAD",
        ),
        (vec!["fusion", "--placement", "1,6000,0,0"], "X_M"),
        (vec!["fusion", "--placement", "1,0,NaN,0"], "Y_M"),
        (vec!["fusion", "--placement", "1,0,0,90"], "FACING_RAD"),
        (
            vec!["fusion", "--placement", "2,0,0,0", "--placement", "2,1,0,0"],
            "placed twice",
        ),
        (
            vec!["fusion", "--targets", "/nonexistent/targets.toml"],
            "/nonexistent/targets.toml",
        ),
    ] {
        let out = common::run(&args);
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(says) && !err.contains("panicked"),
            "{args:?}: {err}"
        );
    }
}
