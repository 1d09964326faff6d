//! Frames and poses between processes over the real shared-memory bus (`ipc::Service`): a
//! subscriber in another process, one that joins late, and one that dies mid-stream.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use agvloc_bus::clock::MonotonicClock;
use agvloc_bus::payload::{FrameHeader, VisionPose, PIXEL_FORMAT_MONO8};
use agvloc_bus::topic::VisionPoseTopic;
use agvloc_bus::{ipc, Bus};
use common::{domain, wait_until, Agvloc};
use std::sync::Arc;

const W: u32 = 320;
const H: u32 = 240;

fn frame_pixels(k: u64) -> Vec<u8> {
    (0..(W * H) as u64)
        .map(|i| ((i * 7 + k * 13) % 256) as u8)
        .collect()
}

fn mean(p: &[u8]) -> f64 {
    p.iter().map(|&b| f64::from(b)).sum::<f64>() / p.len() as f64
}

#[test]
fn frames_and_poses_cross_processes_with_late_and_dying_subscribers() {
    let d = domain("bus");
    let bus = Bus::<ipc::Service>::open(&d, "test-publisher", Arc::new(MonotonicClock)).unwrap();
    let mut frames = bus.frame_publisher((W * H) as usize).unwrap();
    let mut poses = bus.publisher::<VisionPoseTopic>().unwrap();

    let mut steady_frames = Agvloc::spawn(&d, &["bus", "echo", "camera/frame", "--jsonl"]);
    let mut dying = Agvloc::spawn(&d, &["bus", "echo", "camera/frame", "--jsonl"]);
    let mut steady_poses = Agvloc::spawn(&d, &["bus", "echo", "vision/pose", "--jsonl"]);
    wait_until("two frame subscribers", || frames.subscribers() == 2);
    wait_until("one pose subscriber", || poses.subscribers() == 1);

    let header = FrameHeader {
        width: W,
        height: H,
        pixel_format: PIXEL_FORMAT_MONO8,
        exposure_us: 300.0,
        ..Default::default()
    };
    let mut late: Option<Agvloc> = None;
    for k in 0..40u64 {
        // A frame, received whole in the other process(es) before the next is sent.
        let pixels = frame_pixels(k);
        let mut h = header;
        h.msg.t_event_ns = 1_000 + k;
        frames.publish(h, &pixels).unwrap();
        let got = steady_frames.next_json();
        assert_eq!(got["header"]["seq"], k);
        assert_eq!(got["header"]["t_event_ns"], 1_000 + k);
        assert_eq!(got["payload"]["pixel_bytes"], W * H);
        let m = got["payload"]["mean_byte"].as_f64().unwrap();
        assert!((m - mean(&pixels)).abs() < 1e-9, "pixels arrive unchanged");
        if k < 5 {
            assert_eq!(dying.next_json()["header"]["seq"], k);
        }
        if k == 5 {
            // Dies without a goodbye, holding whatever it had.
            dying.child.kill().unwrap();
            dying.child.wait().unwrap();
        }

        let pose = VisionPose {
            x_m: k as f64 * 0.25,
            leds_used: 16,
            frame_seq: k as u32,
            ..Default::default()
        };
        poses.publish(2_000 + k, &pose).unwrap();
        let got = steady_poses.next_json();
        assert_eq!(got["header"]["seq"], k);
        assert_eq!(got["payload"]["x_m"], k as f64 * 0.25);

        if k == 19 {
            let mut c = Agvloc::spawn(
                &d,
                &["bus", "echo", "vision/pose", "--jsonl", "--count", "6"],
            );
            wait_until("the late subscriber", || poses.subscribers() == 2);
            poses.update_connections().unwrap();
            // It receives the newest pose from the history first.
            let first = c.next_json();
            assert_eq!(first["header"]["seq"], 19);
            assert_eq!(first["payload"]["frame_seq"], 19);
            late = Some(c);
        }
        if (20..25).contains(&k) {
            let c = late.as_mut().unwrap();
            assert_eq!(c.next_json()["header"]["seq"], k);
        }
    }
    let mut c = late.take().unwrap();
    assert!(c.wait_success(), "the late subscriber ends after --count");

    // The dead subscriber's resources come back: its node is cleaned up and the publisher
    // counts one frame subscriber again, then carries on as before.
    wait_until("the dead node is cleaned up", || {
        bus.cleanup_dead_nodes();
        frames.subscribers() == 1
    });
    for k in 40..60u64 {
        let mut h = header;
        h.msg.t_event_ns = 1_000 + k;
        frames.publish(h, &frame_pixels(k)).unwrap();
        assert_eq!(steady_frames.next_json()["header"]["seq"], k);
    }
}

/// `bus hz` on a topic with a publisher per node or process (`health`, `log`) does not count
/// their sequence gaps as losses; on its longest duration it ends at its count.
#[test]
fn bus_hz_knows_per_publisher_topics() {
    let d = common::domain("hz");
    for (topic, gaps) in [
        ("imu/sample", serde_json::json!(0)),
        ("log", serde_json::Value::Null),
        ("health", serde_json::Value::Null),
    ] {
        let out = common::run(&[
            "--domain",
            &d,
            "bus",
            "hz",
            topic,
            "--duration-s",
            "1000000000",
            "--count",
            "0",
            "--json",
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(
            (j["messages"].as_u64(), &j["sequence_gaps"]),
            (Some(0), &gaps),
            "{j}"
        );
    }
}
