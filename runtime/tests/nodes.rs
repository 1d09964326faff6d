//! The nodes reached directly, as library code: messages published on a bus of the test's own,
//! the node stepped with the time the test gives, its outputs read back.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use agvloc_bus::clock::{Clock, MonotonicClock};
use agvloc_bus::payload::{
    Health, ImuSample, OdometryTwist, VisionPose, HEALTH_FAULT, HEALTH_OK, STATE_FAULT,
    STATE_TRACKING,
};
use agvloc_bus::topic::{
    FusionPoseTopic, HealthTopic, ImuSampleTopic, OdometryTwistTopic, VisionPoseTopic,
};
use agvloc_bus::{ipc, Bus};
use agvloc_runtime::config::FusionSection;
use agvloc_runtime::nodes::fusion::FusionNode;
use agvloc_runtime::supervisor::SUPERVISOR_NODE;
use agvloc_runtime::{Node, Step};
use std::sync::Arc;

fn bus(domain: &str, name: &str) -> Bus<ipc::Service> {
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock);
    Bus::open(domain, name, clock).unwrap()
}

/// Steps `node` until it has released everything: the host time it is given advances 50 ms a
/// step, so that the reorder window sees the input go quiet.
fn settle(node: &mut FusionNode, now_ns: &mut u64) {
    let mut idle = 0;
    for _ in 0..1000 {
        *now_ns += 50_000_000;
        if node.step(*now_ns).unwrap() == Step::Idle {
            idle += 1;
            if idle == 3 {
                return;
            }
        }
    }
    panic!("the fusion node never went idle");
}

#[test]
fn the_fusion_node_fuses_on_message_time_and_marks_poses_while_the_system_is_in_fault() {
    let domain = format!("rtnodes{}", std::process::id());
    let src = bus(&domain, "source");
    let mut vision = src.publisher::<VisionPoseTopic>().unwrap();
    let mut twist = src.publisher::<OdometryTwistTopic>().unwrap();
    let mut imu = src.publisher::<ImuSampleTopic>().unwrap();
    let mut health = src.publisher::<HealthTopic>().unwrap();
    let out = src.subscriber::<FusionPoseTopic>().unwrap();

    // The rotation centre at the control centre: the pose out is the vision's pose.
    let config = FusionSection {
        rotation_centre_mm: Some([0.0, 0.0]),
        ..FusionSection::default()
    }
    .node_config(std::path::Path::new("."))
    .unwrap();
    let node_bus = bus(&domain, "fusion");
    let mut node = FusionNode::new(&node_bus, config, None).unwrap();
    let mut now = 0u64;

    // The AGV standing at (4, 2) m, yaw 30°: two seconds of 50 Hz IMU, 10 Hz odometry and
    // 10 Hz vision, stamped on message time from 1 s.
    let (x, y, yaw) = (4.0, 2.0, 30f64.to_radians());
    let mut feed = |from_ms: u64, to_ms: u64| {
        for ms in (from_ms..to_ms).step_by(20) {
            let t = 1_000_000_000 + ms * 1_000_000;
            imu.publish(t, &ImuSample::default()).unwrap();
            if ms % 100 == 0 {
                let cov = [1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-4];
                twist
                    .publish(
                        t,
                        &OdometryTwist {
                            covariance: cov,
                            ..Default::default()
                        },
                    )
                    .unwrap();
                let vcov = [1e-6, 0.0, 0.0, 0.0, 1e-6, 0.0, 0.0, 0.0, 1e-6];
                vision
                    .publish(
                        t,
                        &VisionPose {
                            x_m: x,
                            y_m: y,
                            yaw_rad: yaw,
                            covariance: vcov,
                            leds_used: 16,
                            ..Default::default()
                        },
                    )
                    .unwrap();
            }
        }
    };
    feed(0, 2000);
    settle(&mut node, &mut now);
    let mut poses = Vec::new();
    while let Some(m) = out.receive().unwrap() {
        poses.push(m);
    }
    // 10 Hz of message time over two seconds (the first comes once the filter has a fix).
    assert!((15..=21).contains(&poses.len()), "{} poses", poses.len());
    for p in &poses {
        let q = &p.payload;
        assert_eq!(q.state, STATE_TRACKING, "{q:?}");
        assert!(
            (q.x_m - x).abs() < 1e-3 && (q.y_m - y).abs() < 1e-3,
            "{q:?}"
        );
        assert!((q.yaw_rad - yaw).abs() < 1e-4, "{q:?}");
        assert_eq!(q.leds_used, 16);
    }
    // On message time: one pose every 100 ms of event time, whatever the speed of the feed.
    for w in poses.windows(2) {
        assert_eq!(w[1].header.t_event_ns - w[0].header.t_event_ns, 100_000_000);
    }

    // The supervisor declares the system in fault: every pose says so.
    let report = |status| Health {
        status,
        ..Health::named(SUPERVISOR_NODE)
    };
    health
        .publish(src.clock().now_ns(), &report(HEALTH_FAULT))
        .unwrap();
    feed(2000, 3000);
    settle(&mut node, &mut now);
    let mut faulted = Vec::new();
    while let Some(m) = out.receive().unwrap() {
        faulted.push(m.payload);
    }
    assert!(!faulted.is_empty());
    assert!(
        faulted.iter().all(|p| p.state == STATE_FAULT),
        "{faulted:?}"
    );
    assert_eq!(node.fusion_counters().fault_poses, faulted.len() as u64);

    // And well again.
    health
        .publish(src.clock().now_ns(), &report(HEALTH_OK))
        .unwrap();
    feed(3000, 3500);
    settle(&mut node, &mut now);
    let mut after = Vec::new();
    while let Some(m) = out.receive().unwrap() {
        after.push(m.payload);
    }
    assert!(!after.is_empty() && after.iter().all(|p| p.state == STATE_TRACKING));
    assert_eq!(node.counters().errors, 0);
}
