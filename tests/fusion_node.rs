//! The fusion node (`agvloc fusion`) in its own process on the real bus: fed the simulator's
//! odometry, IMU and vision messages, it publishes exactly the poses the fusion library
//! computes from the same messages (bit for bit), at the configured rate of message time.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use agvloc_bus::clock::MonotonicClock;
use agvloc_bus::payload::{ImuSample, OdometryTwist, VisionPose};
use agvloc_bus::topic::{FusionPoseTopic, ImuSampleTopic, OdometryTwistTopic, VisionPoseTopic};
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

#[test]
fn the_node_publishes_what_the_library_computes_from_the_same_messages() {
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

    // The reference: the library fed the messages in the same order, in 0.1 s slices of
    // arrival time (the test publishes a slice, then waits for its poses).
    let mounting = Mounting::forward(2.83);
    let mut reference = FusionCore::new(NodeConfig {
        estimator: EstimatorConfig::default(),
        mounting,
        output_period_ns: 100_000_000,
        vision_extra_cov: nalgebra::Matrix3::zeros(),
        // As `--vision-correlation 0.5,0.1` below: the simulator's vibration.
        vision_correlation: agvloc_fusion::node::VisionCorrelation {
            share: 0.5,
            tau_s: 0.1,
        },
    });
    // The twist of the wheels as they cross the bus (f32 degrees and speeds).
    let odometry_twist = |steer_rad: [f64; 4], speed_mps: [f64; 4]| {
        let steer = steer_rad.map(|r| f64::from(r.to_degrees() as f32).to_radians());
        let speed = speed_mps.map(|s| f64::from(s as f32));
        solve(&rec.geometry, steer, speed, &OdometryConfig::default()).twist
    };
    // Base time: the bus carries host times; any offset works, the node only differences.
    let base = 1_000_000_000_000u64;
    let mut slices: Vec<Vec<(u64, Reading)>> = Vec::new();
    let mut expected: Vec<Vec<[f64; 3]>> = Vec::new();
    for (arrival, e) in &schedule {
        let k = (arrival / 100_000_000) as usize;
        while slices.len() <= k {
            slices.push(Vec::new());
            expected.push(Vec::new());
        }
        slices[k].push((base + e.t_ns, e.reading));
        let t_ns = base + e.t_ns;
        let m = match e.reading {
            Reading::Wheels {
                steer_rad,
                speed_mps,
            } => Message::Twist {
                t_ns,
                twist: odometry_twist(steer_rad, speed_mps),
            },
            Reading::YawRate(w) => Message::YawRate {
                t_ns,
                omega_radps: w,
            },
            Reading::Vision { pose, cov, .. } => Message::Vision { t_ns, pose, cov },
            Reading::Platform(_) => continue,
        };
        if let Some(est) = reference.push(m).unwrap() {
            expected[k].push([est.pose[0], est.pose[1], est.pose[2]]);
        }
    }
    let total: usize = expected.iter().map(Vec::len).sum();
    // 7 s of message time at 10 Hz, from the first vision fix on.
    assert!((69..=71).contains(&total), "{total}");

    let d = domain("fusion");
    let bus = Bus::<ipc::Service>::open(&d, "test-sources", Arc::new(MonotonicClock)).unwrap();
    let mut twist = bus.publisher::<OdometryTwistTopic>().unwrap();
    let mut imu = bus.publisher::<ImuSampleTopic>().unwrap();
    let mut vision = bus.publisher::<VisionPoseTopic>().unwrap();
    let poses = bus.subscriber::<FusionPoseTopic>().unwrap();
    let count = total.to_string();
    let mut node = Agvloc::spawn(
        &d,
        &[
            "fusion",
            "--vision-correlation",
            "0.5,0.1",
            "--count",
            &count,
            "--json",
        ],
    );
    wait_until("the node subscribes", || {
        twist.subscribers() == 1 && imu.subscribers() == 1 && vision.subscribers() == 1
    });
    let mut got = Vec::new();
    for (slice, want) in slices.iter().zip(&expected) {
        for (t_ns, r) in slice {
            match *r {
                Reading::Wheels {
                    steer_rad,
                    speed_mps,
                } => {
                    let o = odometry_twist(steer_rad, speed_mps);
                    let p = OdometryTwist {
                        vx_mps: o.vx_mps,
                        vy_mps: o.vy_mps,
                        omega_radps: o.omega_radps,
                        ..OdometryTwist::default()
                    };
                    twist.publish(*t_ns, &p).unwrap();
                }
                Reading::YawRate(w) => {
                    imu.publish(
                        *t_ns,
                        &ImuSample {
                            yaw_rate_radps: w,
                            ..ImuSample::default()
                        },
                    )
                    .unwrap();
                }
                Reading::Vision { pose, cov, .. } => {
                    let covariance = std::array::from_fn(|i| cov[(i / 3, i % 3)]);
                    vision
                        .publish(
                            *t_ns,
                            &VisionPose {
                                x_m: pose[0],
                                y_m: pose[1],
                                yaw_rad: pose[2],
                                covariance,
                                leds_used: 16,
                                ..VisionPose::default()
                            },
                        )
                        .unwrap();
                }
                Reading::Platform(_) => {}
            }
        }
        // Wait for this slice's poses before the next slice (the node's buffers hold a
        // second of messages; this keeps them far from full).
        let start = Instant::now();
        let mut n = 0;
        while n < want.len() {
            assert!(start.elapsed() < WATCHDOG, "watchdog: poses of a slice");
            match poses.receive().unwrap() {
                Some(m) => {
                    got.push((m.header.t_event_ns, m.payload));
                    n += 1;
                }
                None => std::thread::sleep(std::time::Duration::from_millis(1)),
            }
        }
    }
    let want: Vec<[f64; 3]> = expected.into_iter().flatten().collect();
    assert_eq!(got.len(), want.len());
    for ((t, p), w) in got.iter().zip(&want) {
        assert_eq!([p.x_m, p.y_m, p.yaw_rad], *w, "pose at {t}");
        assert!(p.is_valid());
    }
    // Outputs 0.1 s apart in message time (at the first IMU sample past each tick).
    for pair in got.windows(2).skip(1) {
        let dt = pair[1].0 - pair[0].0;
        assert!((80_000_000..=120_000_000).contains(&dt), "{dt}");
    }
    let summary = node.next_json();
    assert_eq!(summary["poses"], total);
    assert_eq!(summary["errors"], 0);
    assert!(node.wait_success());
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
