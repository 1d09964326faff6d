//! Recording is faithful: messages published on the bus are recorded with their headers and
//! times; replaying the recording and recording again gives the same file content; and the
//! `mcap` Python package reads the file from its stored schemas alone.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use agvloc_bus::clock::MonotonicClock;
use agvloc_bus::payload::*;
use agvloc_bus::topic::*;
use agvloc_bus::{ipc, Bus};
use agvloc_record::{ReadEnd, Reader};
use common::{domain, wait_until, Agvloc};
use std::path::Path;
use std::sync::Arc;

/// Everything in a recording that must survive a replay: topic, times, bytes.
fn content(path: &Path) -> Vec<(String, u64, u64, Vec<u8>)> {
    let mut r = Reader::open(path).unwrap();
    let out = r
        .by_ref()
        .map(|m| {
            let m = m.unwrap();
            (
                m.channel.topic.clone(),
                m.log_time_ns,
                m.publish_time_ns,
                m.data,
            )
        })
        .collect();
    assert_eq!(r.end(), &ReadEnd::Complete);
    out
}

// Counts stay within each topic's subscriber buffer, so no message can be dropped however
// the processes are scheduled.
const POSES: u64 = 20;
const IMU: u64 = 30;
const RAW: u64 = 10;
const FRAMES: u64 = 2;
const TOTAL: u64 = POSES + IMU + RAW + FRAMES;

#[test]
fn record_replay_record_is_identical_and_python_reads_it() {
    let d = domain("rec");
    let dir = common::scratch_dir("record-replay");
    let a = dir.join("a.mcap");
    let b = dir.join("b.mcap");
    let a_s = a.to_str().unwrap();
    let b_s = b.to_str().unwrap();
    let total = TOTAL.to_string();

    let bus = Bus::<ipc::Service>::open(&d, "test-source", Arc::new(MonotonicClock)).unwrap();
    let mut poses = bus.publisher::<VisionPoseTopic>().unwrap();
    let mut imu = bus.publisher::<ImuSampleTopic>().unwrap();
    let mut raw = bus.slice_publisher::<RawPlcTopic>(256).unwrap();
    let mut frames = bus.frame_publisher(64 * 48).unwrap();

    let mut rec_a = Agvloc::spawn(&d, &["record", "--out", a_s, "--count", &total, "--json"]);
    wait_until("the recorder subscribes", || {
        poses.subscribers() == 1
            && imu.subscribers() == 1
            && raw.subscribers() == 1
            && frames.subscribers() == 1
    });

    let mut published = Vec::new();
    for k in 0..IMU {
        let s = ImuSample {
            yaw_rate_radps: 0.01 * k as f64,
            yaw_rad: -1.0 + k as f64 / 7.0,
            counter: k as u32,
            status: 3,
            ..Default::default()
        };
        let h = imu.publish(10_000 + k * 16_666_667, &s).unwrap();
        published.push(("imu/sample", h));
        if k < POSES {
            let p = VisionPose {
                x_m: 12.5 + k as f64 * 1e-3,
                y_m: -3.25,
                yaw_rad: 0.5,
                covariance: [1e-6, 0.0, 0.0, 0.0, 1e-6, 0.0, 0.0, 0.0, 1e-8],
                reprojection_rms_px: 0.02,
                leds_used: 16,
                frame_seq: k as u32,
                target_id: 1,
                camera_id: 0,
            };
            published.push(("vision/pose", poses.publish(5_000 + k, &p).unwrap()));
        }
        if k < RAW {
            let rh = RawHeader {
                msg: MsgHeader {
                    t_event_ns: 7_000 + k,
                    ..Default::default()
                },
                direction: DIRECTION_RX,
                link: 0,
            };
            let bytes: Vec<u8> = (0..64).map(|i| (i + k as u8) ^ 0x5A).collect();
            published.push(("raw/plc", raw.publish(rh, &bytes).unwrap().msg));
        }
        if k < FRAMES {
            let fh = FrameHeader {
                width: 64,
                height: 48,
                pixel_format: PIXEL_FORMAT_MONO8,
                exposure_us: 300.0,
                msg: MsgHeader {
                    t_event_ns: 9_000 + k,
                    ..Default::default()
                },
                ..Default::default()
            };
            let px: Vec<u8> = (0..64 * 48).map(|i| (i % 200) as u8 + k as u8).collect();
            published.push(("camera/frame", frames.publish(fh, &px).unwrap().msg));
        }
    }
    let summary = rec_a.next_json();
    assert!(rec_a.wait_success());
    assert_eq!(summary["messages"], TOTAL);
    assert_eq!(summary["topics"]["imu/sample"], IMU);
    assert_eq!(summary["late"], 0);

    // The recording holds exactly what was published, in publish-time order.
    let first = content(&a);
    assert_eq!(first.len() as u64, TOTAL);
    published.sort_by_key(|(_, h)| h.t_publish_ns);
    for ((topic, log, publ, data), (ptopic, h)) in first.iter().zip(&published) {
        assert_eq!(topic, ptopic);
        assert_eq!(*log, h.t_publish_ns);
        assert_eq!(*publ, h.t_publish_ns);
        let j = agvloc_bus::dynamic::to_json(topic, data).unwrap();
        assert_eq!(j["header"]["seq"], h.seq);
        assert_eq!(j["header"]["t_event_ns"], h.t_event_ns);
    }

    // Replay it into a second recorder: the same content, the same times. (`camera/frame`
    // admits one publisher, as a system has one camera: the source steps aside.)
    drop((poses, imu, raw, frames));
    let mut rec_b = Agvloc::spawn(&d, &["record", "--out", b_s, "--count", &total, "--json"]);
    // --hold keeps the replay's topics open until the recorder has taken everything: a
    // subscriber can take messages only while their publisher lives.
    let mut replay = Agvloc::spawn(
        &d,
        &[
            "replay",
            a_s,
            "--speed",
            "0",
            "--wait-for-subscribers",
            "--hold",
            "--json",
        ],
    );
    let replayed = replay.next_json();
    assert_eq!(replayed["messages"], TOTAL);
    assert_eq!(replayed["truncated"], false);
    assert_eq!(rec_b.next_json()["messages"], TOTAL);
    assert!(rec_b.wait_success());
    assert!(
        replay.child.try_wait().unwrap().is_none(),
        "the replay holds its topics until told to stop"
    );
    drop(replay);
    assert_eq!(content(&b), first, "record → replay → record is identical");

    // Another tool reads the file from its schemas alone.
    let out = std::process::Command::new("python3")
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/python/read_recording.py"
        ))
        .arg(&a)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "python reader failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let py: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let pose = &py["vision/pose"][3];
    assert_eq!(pose["payload"]["x_m"], 12.503);
    assert_eq!(pose["payload"]["covariance[8]"], 1e-8);
    assert_eq!(pose["payload"]["frame_seq"], 3);
    assert_eq!(pose["header"]["t_event_ns"], 5_003);
    assert_eq!(py["imu/sample"].as_array().unwrap().len() as u64, IMU);
    assert_eq!(py["camera/frame"][1]["header"]["width"], 64);
    assert_eq!(py["camera/frame"][1]["payload"]["slice_bytes"], 64 * 48);
    assert_eq!(py["raw/plc"][2]["payload"]["first_bytes"][0], 2 ^ 0x5A);
}
